"""Act with a trained vlndist policy on the Gymnasium env, one decision at a time, and draw the episode.

    python examples/step_by_step.py --run RUN [--split val_unseen] [--episodes 3] [--out episode.png]

``RUN`` is a run directory written by ``vlndist train`` (``vlndist train --config quickstart --out RUN``).
Without ``--run`` the example first trains the packaged ``smoke`` config for a few updates into a temporary
directory, so it runs on its own in under a minute (that policy is barely trained: expect short walks).
Each step prints the viewpoint, the move chosen and its probability; the last episode's picture is saved.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from vlndist.agent import Agent


def smoke_run(out: Path, updates: int) -> Path:
    """A few updates of the packaged smoke config (the synthetic world), stopped by its update count."""
    from learner.config import load_config
    from learner.local import train

    config = load_config("smoke", [f"phases=[{{algo: bc, updates: {updates}}}]", f"eval_every={updates}"])
    train(config, out, quiet=True)
    return out


def run_episode(agent: Agent, env, seed: int | None) -> dict:
    obs, info = env.reset(seed=seed)
    print(f"\n{info['instr_id']}: {info['instruction']}")
    done, step = False, 0
    while not done:
        probs = agent.probabilities(env)
        action = int(np.argmax(probs))
        move = "STOP" if action == info["stop_action"] else f"-> {info['candidates'][action]} (via {info['candidate_from'][action]})"
        print(f"  step {step}: at {info['viewpoint']}  {move}  p={probs[action]:.2f}")
        obs, reward, terminated, truncated, info = env.step(action)
        done, step = terminated or truncated, step + 1
    m = info["metrics"]
    print(f"  done after {step} decisions: success {m['sr']:.0f}, nDTW {m['ndtw']:.2f}, "
          f"{m['ne']:.1f} m from the goal")
    return m


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", help="run directory of vlndist train (default: train the smoke config briefly)")
    p.add_argument("--data", help="data directory (default: the one the run's config names)")
    p.add_argument("--split", default="val_seen")
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="episode.png", help="picture of the last episode (PNG)")
    p.add_argument("--smoke-updates", type=int, default=20, help="updates of the smoke run made without --run")
    args = p.parse_args(argv)

    with tempfile.TemporaryDirectory() as tmp:
        run = Path(args.run) if args.run else smoke_run(Path(tmp) / "smoke", args.smoke_updates)
        agent = Agent.load(run, data=args.data)
        env = agent.make_env(split=args.split, render_mode="rgb_array")
        results = [run_episode(agent, env, args.seed if i == 0 else None) for i in range(args.episodes)]
        picture = env.render()
        env.close()

    import matplotlib.image

    matplotlib.image.imsave(args.out, picture)
    sr = np.mean([m["sr"] for m in results])
    print(f"\n{len(results)} episodes of {args.split}: SR {sr:.2f}; last episode drawn in {args.out} "
          f"({picture.shape[1]}x{picture.shape[0]})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
