"""examples/ runs: the step-by-step script on a briefly trained run, and the Python agent it uses walks the
same greedy path as the server's /v1/navigate for the same episode."""

from __future__ import annotations

import asyncio
import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "step_by_step.py"


def load_example():
    spec = importlib.util.spec_from_file_location("step_by_step", EXAMPLE)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory) -> Path:
    return load_example().smoke_run(tmp_path_factory.mktemp("example") / "run", 4)


def test_step_by_step_example(smoke_run, tmp_path, capsys):
    out = tmp_path / "episode.png"
    assert load_example().main(["--run", str(smoke_run), "--episodes", "2", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert text.count("step 0: at ") == 2 and text.count("done after ") == 2
    assert "2 episodes of val_seen: SR" in text
    import matplotlib.image

    img = matplotlib.image.imread(out)
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 200
    assert img[..., :3].std() > 0.05  # a picture, not a blank page


@pytest.mark.slow
def test_step_by_step_example_trains_its_own_run(tmp_path):
    """Without --run the script trains the packaged smoke config first (as a new user runs it)."""
    r = subprocess.run([sys.executable, str(EXAMPLE), "--smoke-updates", "3", "--episodes", "1", "--out", "ep.png"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "1 episodes of val_seen" in r.stdout and (tmp_path / "ep.png").stat().st_size > 10_000


def test_agent_walks_the_servers_greedy_path(smoke_run):
    from vlndist.agent import Agent
    from vlndist.serve.engine import Engine
    from vlndist.serve.loading import resolve_policy
    from vlndist.serve.schemas import NavigateRequest, parse

    agent = Agent.load(smoke_run)
    src = resolve_policy(str(smoke_run))
    engine = Engine.load(src.policy_dir, src.data_dir)

    async def decide(d):
        return engine.decide([d])[0]

    env = agent.make_env(split="val_seen")
    episodes = env.unwrapped.env.episodes
    for i in range(4):
        obs, info = env.reset(seed=0) if i == 0 else env.reset()
        ep = episodes[int(env.unwrapped.batch_observation["episode"][0])]
        done, steps = False, 0
        while not done:
            probs = agent.probabilities(env)
            assert probs.sum() == pytest.approx(1.0) and (probs[obs["action_mask"] == 0] == 0).all()
            obs, _, terminated, truncated, info = env.step(int(np.argmax(probs)))
            done, steps = terminated or truncated, steps + 1
        req = parse(NavigateRequest, {"scan": ep.scan, "viewpoint": ep.start, "heading": ep.heading,
                                      "instruction": ep.instruction})
        served = asyncio.run(engine.navigate(req, decide))
        assert info["trajectory"] == served["trajectory"] and steps == served["steps"]


def test_agent_sampling_follows_its_seed(smoke_run):
    from vlndist.agent import Agent

    agent = Agent.load(smoke_run)
    env = agent.make_env(split="val_seen")

    def walk(seed):
        agent.seed(seed)
        env.reset(seed=0)
        done, info = False, {}
        while not done:
            _, _, terminated, truncated, info = env.step(agent.act(env, sample=True))
            done = terminated or truncated
        return info["trajectory"]

    assert walk(3) == walk(3)
    assert len({tuple(walk(s)) for s in range(8)}) > 1  # sampling, not argmax


def test_agent_names_what_is_missing(tmp_path):
    from vlndist.agent import Agent

    with pytest.raises(FileNotFoundError, match="no such run"):
        Agent.load(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match="no saved policy"):
        Agent.load(tmp_path)
