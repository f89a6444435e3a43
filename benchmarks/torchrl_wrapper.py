"""TorchRL's ``PettingZooWrapper`` over ``PatrolEnv``: the env in TorchRL, unchanged, for a few
random masked steps.

Needs the optional ``[marl]`` extra (torch, CPU build, and torchrl; the test extra leaves them
out, see pyproject.toml), in a virtual environment of its own:

    python3.11 -m venv /tmp/venv_marl && /tmp/venv_marl/bin/pip install -e '.[marl]'
    /tmp/venv_marl/bin/python benchmarks/torchrl_wrapper.py [--world C] [--method amarl] [--steps 60]

It wraps ``PatrolEnv`` (``invalid_action="raise"``, so that any action outside a mask would stop
the run) in ``PettingZooWrapper(use_mask=True, return_state=True)``, prints the specs TorchRL
builds from the env's spaces, and runs ``--steps`` steps of TorchRL's random policy
(``env.rand_action``, which samples every robot's action within its ``action_mask``), resetting
when an episode ends. Each step is checked against the env: a robot that was not deciding took
the no-op, a deciding one a target, and the infos (``needs_action``, ``cost``, ...) arrived as
tensors. Results go to ``benchmarks/results/torchrl_wrapper.md`` (and ``.json``).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from _common import git_commit  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
ALLOCATION_C = {"robot_0": ["p1", "p4"], "robot_1": ["p2", "p3"]}  # Map C's cold allocation


def run(world: str, fleet: str, method: str, steps: int, seed: int) -> dict:
    """Wrap the env, take ``steps`` random masked steps; what was seen, as a dict."""
    import pettingzoo
    import tensordict
    import torch
    import torchrl
    from torchrl.envs import PettingZooWrapper
    from torchrl.envs.utils import step_mdp

    from amarl_sim.env import PatrolEnv
    from amarl_sim.plant import load_plant

    plant = load_plant(world, fleet, progress=False)
    allocation = ALLOCATION_C if method == "amarl" and world == "C" else None
    if method == "amarl" and allocation is None:
        raise SystemExit("--method amarl has a built-in allocation for Map C only")
    penv = PatrolEnv(plant, allocation=allocation)
    env = PettingZooWrapper(penv, use_mask=True, return_state=True, seed=seed)
    torch.manual_seed(seed)
    group = next(iter(env.group_map))
    agents = env.group_map[group]
    noop = penv.noop_action
    specs = {
        "group_map": env.group_map,
        "observation_spec": str(env.observation_spec),
        "action_spec": str(env.full_action_spec),
        "info_keys": sorted(env.observation_spec[group]["info"].keys()),
    }
    t0 = time.perf_counter()
    td = env.reset()
    decisions = noops = episodes = 0
    outcomes: list[str] = []
    for _ in range(steps):
        needs = td[group, "info", "needs_action"].bool().tolist()
        td = env.rand_action(td)
        actions = td[group, "action"].tolist()
        mask = td[group, "action_mask"]
        for k, a in enumerate(actions):
            if not mask[k, a]:
                raise AssertionError(f"{agents[k]}: TorchRL sampled {a} outside the mask")
            if needs[k]:
                decisions += 1
                if a == noop:
                    raise AssertionError(f"{agents[k]} was deciding and took the no-op")
            else:
                noops += 1
                if a != noop:
                    raise AssertionError(f"{agents[k]} was busy and took {a}, not the no-op")
        td = env.step(td)
        if td["next", "done"].any():
            episodes += 1
            outcomes.append(penv.episode_report()["outcome"])
            td = env.reset()
        else:
            td = step_mdp(td)
    wall = time.perf_counter() - t0
    env.close()
    return {
        "world": world, "fleet": fleet, "method": method, "steps": steps, "seed": seed,
        "decisions": decisions, "noop_actions_of_busy_robots": noops,
        "episodes_ended": episodes, "outcomes": outcomes, "wall_s": round(wall, 2),
        "versions": {"torch": torch.__version__, "torchrl": torchrl.__version__,
                     "tensordict": tensordict.__version__, "pettingzoo": pettingzoo.__version__,
                     "python": platform.python_version()},
        "specs": specs,
    }


def write_results(res: dict, stem: Path) -> None:
    res = {**res, "commit": git_commit(), "machine": platform.platform()}
    stem.with_suffix(".json").write_text(json.dumps(res, indent=2) + "\n")
    v = res["versions"]
    lines = [
        "# TorchRL's PettingZooWrapper over PatrolEnv",
        "",
        f"`benchmarks/torchrl_wrapper.py --world {res['world']} --method {res['method']} "
        f"--steps {res['steps']} --seed {res['seed']}`, commit {res['commit']}, "
        f"{res['machine']}; torch {v['torch']}, torchrl {v['torchrl']}, tensordict "
        f"{v['tensordict']}, pettingzoo {v['pettingzoo']}, Python {v['python']}.",
        "",
        f"- {res['steps']} steps of TorchRL's random masked policy in {res['wall_s']} s: "
        f"{res['decisions']} decisions (a target each), {res['noop_actions_of_busy_robots']} "
        "no-ops of busy robots, no action outside a mask (the env raises on one).",
        f"- {res['episodes_ended']} episodes ended (outcomes: "
        f"{', '.join(res['outcomes']) or 'none'}); the wrapper is reset after each.",
        f"- Groups: `{res['specs']['group_map']}`; per-robot infos as tensors: "
        f"{', '.join(res['specs']['info_keys'])}.",
        "",
        "Installed into a virtual environment of its own (`python3.11 -m venv /tmp/venv_marl && "
        "/tmp/venv_marl/bin/pip install -e '.[marl]'`): torch's CPU build (a 190 MB wheel, "
        "0.75 GB installed) instead of the registry's default build, which pulls several GB of "
        "CUDA libraries; the whole environment is about 2 GB.",
        "",
        "## The specs TorchRL built from the env's spaces",
        "",
        "```",
        res["specs"]["observation_spec"],
        "",
        res["specs"]["action_spec"],
        "```",
        "",
    ]
    stem.with_suffix(".md").write_text("\n".join(lines))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--world", default="C")
    ap.add_argument("--fleet", default="runner,runner")
    ap.add_argument("--method", default="amarl", choices=["rl", "amarl"])
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(RESULTS / "torchrl_wrapper"), help="output stem")
    args = ap.parse_args()
    res = run(args.world, args.fleet, args.method, args.steps, args.seed)
    write_results(res, Path(args.out))
    print(json.dumps({k: v for k, v in res.items() if k != "specs"}, indent=2))
    print(res["specs"]["observation_spec"])


if __name__ == "__main__":
    main()
