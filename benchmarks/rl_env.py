"""The speed of sogm.rl's fast planar navigation environment, beside the full 3D simulator it stands in for.

    .venv/bin/python benchmarks/rl_env.py [--seconds 4] [--seed 1000] [--vec 4] [--processes 2]

Prints, on the same episodes (sogm nav's set-up, seeds from --seed, LOW / MEDIUM / HIGH in turn) and random
actions:
  - the parts of one step: the 360-beam scan (footprint geometry, people as discs), the crowd's ORCA step
    (sogm.simulator.crowd, the same people `sogm nav` has), and Simulation.step with the VLP-32C rendered
    (what `sogm nav` and `sogm nav --policy` pay a step)
  - environment steps per second: one NavEnv per crowd level, N NavEnvs in one process (SB3's DummyVecEnv) and
    in worker processes (SubprocVecEnv), and the ratio to the 3D simulator's steps per second
Reset costs (a new world is built, ~0.3 s, or a cached one restored) are included in the env rates.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402


def per_call(fn, seconds: float) -> float:
    """Mean seconds per call of fn over about `seconds`."""
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fn()
        n += 1
    return (time.perf_counter() - t0) / n


def env_rate(env, seconds: float, seed: int) -> float:
    """Steps per second of one NavEnv under random actions, resets included."""
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, 2))
        n += 1
        if term or trunc:
            env.reset()
    return n / (time.perf_counter() - t0)


def vec_rate(venv, seconds: float) -> float:
    venv.reset()
    rng = np.random.default_rng(0)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        venv.step(rng.uniform(-1, 1, (venv.num_envs, 2)).astype(np.float32))
        n += venv.num_envs
    return n / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=4.0, help="per measurement")
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--vec", type=int, default=4, help="environments in one process")
    p.add_argument("--processes", type=int, default=2, help="environments in worker processes (under 2: skip)")
    a = p.parse_args()
    import dataclasses

    from sogm.navigation.runner import episode_plan
    from sogm.rl.config import EnvConfig
    from sogm.rl.env import NavEnv, make_vec_env
    from sogm.rl.raycast import cast
    from sogm.simulator import Simulation

    print(f"cpu threads: 1 (OMP_NUM_THREADS), os.cpu_count {os.cpu_count()}, load {os.getloadavg()[0]:.1f}")
    print("| crowd | people | scan ms | crowd step ms | 3D Simulation.step ms | NavEnv steps/s | 3D steps/s | ratio |")
    print("|---|---|---|---|---|---|---|---|")
    rates = []
    for seed, crowd in episode_plan(3, a.seed + 2):  # LOW, MEDIUM, HIGH
        cfg = dataclasses.replace(EnvConfig(), seed=seed, episodes=1, crowds=(crowd,))
        env = NavEnv(cfg)
        env.reset(seed=0)
        people = env._people()
        scan = per_call(lambda: cast(env.xy, env.yaw, 360, 8.0, env.ep.scene, people), a.seconds / 4)
        crowd_obj = env.ep.nav.sim.crowd
        snap = crowd_obj.snapshot()
        step = per_call(lambda: crowd_obj.step(env.xy, np.zeros(2)), a.seconds / 4)
        crowd_obj.restore(snap)
        sim = Simulation(seed=seed, crowd=crowd, session_index=1, drive="twist", inattentive=cfg.inattentive)
        full = per_call(lambda: sim.step((0.5, 0.2), render=True), a.seconds / 2)
        rate = env_rate(env, a.seconds, seed)
        rates.append(rate)
        print(f"| {crowd} | {crowd_obj.n} | {1e3 * scan:.2f} | {1e3 * step:.2f} | {1e3 * full:.0f} | {rate:.0f} | "
              f"{1 / full:.1f} | {rate * full:.0f}x |")
    cfg = dataclasses.replace(EnvConfig(), seed=a.seed, episodes=24)
    print(f"\nmean over the three crowd levels: {np.mean(rates):.0f} steps/s (one NavEnv, one thread)")
    venv = make_vec_env(cfg, a.vec, 0)
    print(f"{a.vec} NavEnvs in one process (DummyVecEnv): {vec_rate(venv, a.seconds * 2):.0f} steps/s")
    venv.close()
    if a.processes > 1:
        venv = make_vec_env(cfg, a.processes, 0, processes=True)
        print(f"{a.processes} NavEnvs in {a.processes} processes (SubprocVecEnv): "
              f"{vec_rate(venv, a.seconds * 2):.0f} steps/s")
        venv.close()


if __name__ == "__main__":
    main()
