"""Packaging: the configs ship inside the package and are found by name; the real data comes from --data, the
config or VLNDIST_R2R_DIR and from nowhere else; every third-party import is a declared dependency whose
bounds the installed version meets; and the wheel, installed into a fresh virtual environment, lists the
configs and trains from an empty folder outside the checkout (slow)."""

from __future__ import annotations

import ast
import importlib.metadata as md
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from argparse import Namespace
from pathlib import Path

import pytest

from learner.config import config_description, config_dir, find_config, load_config, packaged_configs
from vlndist import cli

ROOT = Path(__file__).resolve().parents[1]
OWN = ("vlndist", "learner", "actors")
TINY_TRAIN = ["phases=[{algo: bc, updates: 2}]", "eval_every=2", "eval_limit=8", "eval_splits=[val_seen]"]


def _canon(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


# --- configs by name ------------------------------------------------------------------------------------
def test_a_packaged_config_is_found_by_name_and_a_path_still_works(tmp_path, monkeypatch):
    assert config_dir().resolve() == (ROOT / "configs").resolve()  # the checkout: its configs/ is the one copy
    assert set(packaged_configs()) == {p.stem for p in (ROOT / "configs").glob("*.yaml")}
    by_name, by_file = load_config("smoke", ["lr=0.002"]), load_config(ROOT / "configs" / "smoke.yaml", ["lr=0.002"])
    assert by_name.to_dict() == by_file.to_dict() and by_name.lr == 0.002
    assert find_config("quickstart.yaml") == find_config("quickstart") == ROOT / "configs" / "quickstart.yaml"
    mine = tmp_path / "smoke"  # a file of the same name as a packaged config: the file wins
    mine.write_text("name: mine\nphases: [{algo: bc, updates: 1}]\n")
    monkeypatch.chdir(tmp_path)
    assert load_config("smoke").name == "mine"
    with pytest.raises(ValueError, match=r"no packaged config of that name \(packaged: quickstart, .*smoke"):
        load_config("smokey")
    with pytest.raises(ValueError, match="no such file"):
        load_config(tmp_path / "elsewhere" / "smoke.yaml")


def test_vlndist_configs_lists_every_packaged_config_with_its_description(capsys):
    assert cli.main(["configs"]) == 0
    out = capsys.readouterr().out
    lines = {line.split()[0]: line for line in out.splitlines()[1:]}
    assert set(lines) == set(packaged_configs())
    assert lines["smoke"].split(None, 1)[1] == ("A one-minute end-to-end run for tests: behaviour cloning, a little "
                                                "DAgger and REINFORCE, tiny model.")
    for name, path in packaged_configs().items():
        desc = config_description(path)
        assert desc and len(desc) <= 100 and desc in lines[name], name
        assert not desc.startswith("#")


def test_train_refuses_an_unknown_config_name_listing_the_packaged_ones(capsys):
    assert cli.main(["train", "--config", "no_such_config"]) == 2
    err = capsys.readouterr().err
    assert "no_such_config" in err and "quickstart" in err and "vlndist configs" in err


# --- where the real data comes from ------------------------------------------------------------------------
def test_data_r2r_comes_from_data_the_config_or_the_variable_and_nowhere_else(tmp_path, monkeypatch, tiny):
    from vlndist.data.paths import r2r_dir

    monkeypatch.delenv("VLNDIST_R2R_DIR", raising=False)
    assert r2r_dir() is None  # no default beside the checkout, even where ../shared/data/r2r exists
    config = load_config("r2r_tree_reinforce")
    with pytest.raises(FileNotFoundError) as e:
        config.data_spec.resolve()
    for source in ("--data DIR", "config key data", "VLNDIST_R2R_DIR"):
        assert source in str(e.value)
    monkeypatch.setenv("VLNDIST_R2R_DIR", str(tmp_path / "nowhere"))
    with pytest.raises(FileNotFoundError, match=r"VLNDIST_R2R_DIR=.*nowhere.*no connectivity/.*--data DIR"):
        config.data_spec.resolve()
    monkeypatch.setenv("VLNDIST_R2R_DIR", str(tiny))
    assert config.data_spec.resolve() == tiny.resolve()
    # vlndist train --data DIR replaces the config's data (here over a wrong VLNDIST_R2R_DIR)
    monkeypatch.setenv("VLNDIST_R2R_DIR", str(tmp_path / "nowhere"))
    args = Namespace(set=["lr=0.002"], data=str(tiny))
    assert cli._load_train_config(args, "r2r_tree_reinforce").data_spec.resolve() == tiny.resolve()
    assert load_config("r2r_tree_reinforce", [f"data={tiny}"]).data_spec.resolve() == tiny.resolve()
    # a Ray job (python -m learner) takes data: r2r from an absolute VLNDIST_R2R_DIR and refuses a relative one
    from learner.__main__ import job_paths_problem

    monkeypatch.setenv("VLNDIST_R2R_DIR", str(tiny.resolve()))
    assert job_paths_problem(str(tmp_path / "run"), config, None, in_job=True) is None
    monkeypatch.setenv("VLNDIST_R2R_DIR", "data/r2r")
    assert "VLNDIST_R2R_DIR='data/r2r' is relative" in job_paths_problem(str(tmp_path / "run"), config, None, True)


# --- dependencies -------------------------------------------------------------------------------------------
def _declared() -> dict:
    tomllib = pytest.importorskip("tomllib")
    from packaging.requirements import Requirement

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    return {_canon(Requirement(r).name): Requirement(r) for r in project["dependencies"]}


def _third_party_imports() -> dict[str, str]:
    """top-level module -> a file importing it, for every absolute import in the packages' code."""
    found = {}
    for pkg in OWN:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                names = []
                if isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    names = [node.module]
                for name in names:
                    top = name.split(".")[0]
                    if top not in OWN and top not in sys.stdlib_module_names and top != "__future__":
                        found.setdefault(top, str(path.relative_to(ROOT)))
    return found


def test_every_imported_distribution_is_declared_and_the_installed_versions_meet_the_bounds():
    declared = _declared()
    providers = md.packages_distributions()
    imports = _third_party_imports()
    assert {"torch", "mlflow", "matplotlib", "pydantic", "yaml"} <= set(imports)
    for module, where in sorted(imports.items()):
        dists = {_canon(d) for d in providers.get(module, [])}
        assert dists & set(declared), (f"{where} imports {module} (distribution {', '.join(sorted(dists)) or '?'}), "
                                       "which pyproject.toml does not declare")
    for name, req in declared.items():
        installed = md.version(name)
        assert req.specifier.contains(installed, prereleases=True), f"installed {name} {installed} is outside {req}"
    # the code calls mlflow 3's APIs (log_model(name=...), logged models): a 2.x must not satisfy the bound
    assert not declared["mlflow"].specifier.contains("2.22.0")
    assert declared["mlflow"].specifier.contains("3.0.0")
    # torch stays a range: an installed CPU or CUDA build is kept
    torch = declared["torch"].specifier
    assert not any(s.operator in ("==", "===") for s in torch) and torch.contains("2.2.0") and torch.contains("2.13.0")


# --- the wheel, installed -----------------------------------------------------------------------------------
def _source_copy(dst: Path) -> Path:
    """The checkout's files (tracked and untracked, not ignored) in ``dst``: a build that sees no stale
    build/ folder and writes nothing into the checkout."""
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("needs git to list the checkout's files")
    files = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                           capture_output=True, check=True).stdout.decode().split("\0")
    for rel in filter(None, files):
        src = ROOT / rel
        if src.is_file():
            (dst / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst / rel)
    return dst


@pytest.mark.slow
def test_the_wheel_installed_in_a_fresh_venv_lists_the_configs_and_trains_from_an_empty_folder(tmp_path):
    src = _source_copy(tmp_path / "src")
    wheels = tmp_path / "wheels"
    # no network: the build backend of this environment (setuptools), the package alone (--no-deps)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-q",
                    "-w", str(wheels), str(src)], check=True, capture_output=True, timeout=300)
    (wheel,) = wheels.glob("vlndist-*.whl")
    with zipfile.ZipFile(wheel) as z:
        packaged = {n.removeprefix("vlndist/configs/"): z.read(n) for n in z.namelist()
                    if n.startswith("vlndist/configs/") and n.endswith(".yaml")}
        assert not [n for n in z.namelist() if n.startswith("configs/")], "configs/ must ship inside the package"
        viewer = {n.removeprefix("vlndist/serve/viewer_static/"): z.read(n) for n in z.namelist()
                  if n.startswith("vlndist/serve/viewer_static/")}
    assert viewer == {p.name: p.read_bytes() for p in (ROOT / "vlndist/serve/viewer_static").iterdir()}
    assert packaged == {p.name: p.read_bytes() for p in (ROOT / "configs").glob("*.yaml")}

    # a fresh venv; the dependencies (torch, ray, mlflow, ...) are this environment's, seen through a .pth
    # line (its site-packages, whose own .pth files, like an editable vlndist's, are not run): only the
    # wheel is installed, so the vlndist that runs is the wheel's
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    site = Path(subprocess.run([py, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"], check=True,
                               capture_output=True, text=True).stdout.strip())
    (site / "zz_test_dependencies.pth").write_text(sysconfig.get_path("purelib") + "\n")
    subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "--no-index", "-q",
                    str(wheel)], check=True, capture_output=True, timeout=300)

    work = tmp_path / "empty"
    work.mkdir()
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "VIRTUAL_ENV", "VLNDIST_RUNS", "MLFLOW_TRACKING_URI", "VLNDIST_R2R_DIR")}
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}"

    def run(*argv, timeout=300):
        p = subprocess.run(list(argv), cwd=work, env=env, capture_output=True, text=True, timeout=timeout)
        assert p.returncode == 0, f"{argv}: rc {p.returncode}\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}"
        return p.stdout

    where = run(str(py), "-c", "import vlndist, learner, actors; print(vlndist.__file__, learner.__file__, "
                               "actors.__file__)")
    for f in where.split():
        assert Path(f).resolve().is_relative_to(venv.resolve()), f"{f} is not the wheel's (under {venv})"
    assert not list(work.iterdir())

    out = run(str(venv / "bin" / "vlndist"), "configs")
    assert str(site / "vlndist" / "configs") in out
    assert {line.split()[0] for line in out.splitlines()[1:]} == {p.stem for p in (ROOT / "configs").glob("*.yaml")}

    out = run(str(venv / "bin" / "vlndist"), "train", "--config", "smoke", *[f"--set={s}" for s in TINY_TRAIN])
    (run_dir,) = (work / "runs").glob("smoke-*")
    assert "best policy" in out and (run_dir / "model_uri.txt").is_file()
    assert (run_dir / "policy" / "policy.json").is_file()
    assert sorted(p.name for p in work.iterdir()) == ["runs"]  # nothing else in the folder it ran from

    # the real data comes only from --data, the config or VLNDIST_R2R_DIR: an installed copy has no default
    p = subprocess.run([str(venv / "bin" / "vlndist"), "train", "--config", "r2r_tree_reinforce"], cwd=work, env=env,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 2 and "--data DIR" in p.stderr and "VLNDIST_R2R_DIR" in p.stderr, p.stderr
    assert not list((work / "runs").glob("r2r_tree_reinforce-*"))  # refused before a run directory is made
