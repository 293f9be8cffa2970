"""PPO training (stable-baselines3) on NavEnv, resumable, with checkpoints, TensorBoard logs and per-episode
reward terms.

    OUT/checkpoints/ppo_<steps>_steps.zip   every `checkpoint_every` steps; a rerun resumes from the latest
    OUT/tb/                                 TensorBoard logs (SB3's, plus terms/<name> and rollout/success)
    OUT/episodes.jsonl                      one line per training episode: steps so far, success, reward terms
    OUT/policy.zip, OUT/policy.json         the trained policy and what it needs to be reloaded (the EnvConfig,
                                            the PPO settings, the steps trained)
"""

from __future__ import annotations

import json
import re
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from tqdm import tqdm

from sogm.core.errors import SogmError
from sogm.core.io import write_json, write_text
from sogm.core.settings import apply_settings, as_settings
from sogm.rl.config import EnvConfig
from sogm.rl.env import make_vec_env, observation_size

CHECKPOINT = re.compile(r"ppo_(\d+)_steps\.zip")


@dataclass(frozen=True)
class PPOConfig:
    """stable-baselines3 PPO settings: its defaults, but for a larger network (128 x 128, for a 365+ input), its
    2048-step rollout shared by 4 environments (envs x n_steps) and batches of 256."""

    envs: int = 4  # environments stepped together (DummyVecEnv, one process)
    n_steps: int = 512  # per environment per rollout
    batch_size: int = 256
    n_epochs: int = 10
    learning_rate: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.0
    net_arch: tuple = (128, 128)
    seed: int = 0


def policy_config_path(policy: Path) -> Path:
    return Path(policy).with_suffix(".json")


def load_model(path: str | Path, **kwargs):
    """An SB3 PPO model from a policy or checkpoint zip (kwargs to PPO.load); a truncated or foreign file is a
    SogmError naming it."""
    from stable_baselines3 import PPO  # slow to import

    try:
        return PPO.load(str(path), device="cpu", **kwargs)
    except Exception as e:  # a truncated or foreign zip: SB3 raises anything from zipfile, pickle or torch
        raise SogmError(f"not a stable-baselines3 policy ({type(e).__name__}: {e})", path) from None


def env_from_settings(changes: dict, where: Path) -> EnvConfig:
    """The EnvConfig a settings file's "env" section gives, its errors naming the file."""
    try:
        return apply_settings(EnvConfig(), changes, where)
    except SogmError as e:
        raise SogmError(e.problem, e.path or where) from None


def load_policy(path: str | Path):
    """(SB3 PPO model, EnvConfig) of a policy file written by train (its json beside it)."""
    path = Path(path)
    if not path.is_file():
        raise SogmError("no such policy file", path)
    meta_path = policy_config_path(path)
    if not meta_path.is_file():
        raise SogmError(f"the policy has no {meta_path.name} beside it (its environment's settings)", path)
    try:
        meta = json.loads(meta_path.read_text())
        cfg = env_from_settings(meta["env"], meta_path)
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, AttributeError) as e:
        raise SogmError(f"not a policy's settings file ({type(e).__name__}: {e})", meta_path) from None
    model = load_model(path)
    check_observation(model, cfg, path)
    return model, cfg


def check_observation(model, cfg: EnvConfig, path: Path) -> None:
    """Refuse a policy whose network reads another observation than its settings' environment gives."""
    want, got = (observation_size(cfg),), tuple(model.observation_space.shape)
    if got != want:
        raise SogmError(f"the policy reads observations of shape {got}, and the environment of its recorded "
                        f"settings gives {want}: the settings are not this policy's", path)


def checkpoint_steps(path: Path) -> int | None:
    """The steps of a checkpoint named ppo_<steps>_steps.zip, None for another name."""
    m = CHECKPOINT.fullmatch(Path(path).name)
    return int(m.group(1)) if m else None


def checkpoints(folder: Path) -> list[tuple[int, Path]]:
    """A training folder's checkpoints, (steps, path) in order of steps."""
    found = ((checkpoint_steps(p), p) for p in Path(folder).glob("ppo_*_steps.zip"))
    return sorted((n, p) for n, p in found if n is not None)


def latest_checkpoint(folder: Path) -> tuple[Path | None, int]:
    found = checkpoints(folder)
    return (found[-1][1], found[-1][0]) if found else (None, 0)


def _callbacks(out: Path, every: int, envs: int, total: int, start: int, progress: bool):
    from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback  # slow to import

    class EpisodeLog(BaseCallback):
        """Per training episode: a line of OUT/episodes.jsonl, the reward terms and success in TensorBoard, and
        the progress bar."""

        def _on_training_start(self) -> None:
            self.bar = tqdm(total=total, initial=start, desc="ppo", unit="step", disable=not progress, mininterval=2.0)
            self.log = open(out / "episodes.jsonl", "a")
            self.recent: list[bool] = []

        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                if "reward_terms" not in info:
                    continue
                self.recent = (self.recent + [info["success"]])[-100:]
                for k, v in info["reward_terms"].items():
                    self.logger.record_mean(f"terms/{k}", v)
                self.logger.record_mean("rollout/success", float(info["success"]))
                self.log.write(json.dumps({"steps": int(self.num_timesteps), "success": info["success"],
                                           "episode": list(info["nav_episode"]), "terms": info["reward_terms"],
                                           "collision_ratio": info["measures"]["collision_ratio"]}) + "\n")
            if self.recent:
                self.bar.set_postfix(success=f"{sum(self.recent) / len(self.recent):.2f}", refresh=False)
            self.bar.update(max(min(self.num_timesteps, total) - self.bar.n, 0))
            return True

        def _on_training_end(self) -> None:
            self.bar.close()
            self.log.close()

    ckpt = CheckpointCallback(save_freq=max(every // envs, 1), save_path=str(out / "checkpoints"), name_prefix="ppo")
    return CallbackList([ckpt, EpisodeLog()])


def train(out: Path, cfg: EnvConfig, steps: int, ppo: PPOConfig | None = None, checkpoint_every: int = 50_000,
          progress: bool = True) -> Path:
    """Train (or resume) a PPO policy for `steps` environment steps in all; -> OUT/policy.zip. A rerun of the
    same folder resumes from the newest of its latest checkpoint and its policy.zip (never replacing a policy by
    an older one); one with other settings is refused."""
    import torch  # slow to import
    from stable_baselines3 import PPO

    ppo = ppo or PPOConfig()
    if steps < 1 or checkpoint_every < 1 or ppo.envs < 1:
        raise SogmError(f"steps, checkpoint_every and envs must be >= 1, got {steps}, {checkpoint_every}, {ppo.envs}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    settings = {"env": as_settings(cfg), "ppo": asdict(ppo)}
    _record(out / "settings.json", settings)
    policy = out / "policy.zip"
    start, done = _resume_point(out, policy)
    if done >= steps and start == policy:  # finished: the policy is already the newest
        return policy
    _trim_log(out / "episodes.jsonl", done)  # what a stopped run logged past its resume point is run again
    torch.set_num_threads(1)
    venv = make_vec_env(cfg, ppo.envs, ppo.seed)
    if start is not None:
        model = load_model(start, env=venv, tensorboard_log=str(out / "tb"))
    else:
        model = PPO("MlpPolicy", venv, n_steps=ppo.n_steps, batch_size=ppo.batch_size, n_epochs=ppo.n_epochs,
                    learning_rate=ppo.learning_rate, gamma=ppo.gamma, gae_lambda=ppo.gae_lambda,
                    clip_range=ppo.clip_range, ent_coef=ppo.ent_coef, seed=ppo.seed, device="cpu", verbose=0,
                    policy_kwargs={"net_arch": list(ppo.net_arch)}, tensorboard_log=str(out / "tb"))
    t0 = time.perf_counter()
    if done < steps:
        model.learn(steps - done, callback=_callbacks(out, checkpoint_every, ppo.envs, steps, done, progress),
                    reset_num_timesteps=start is None, tb_log_name="ppo")
    venv.close()
    model.save(str(policy))
    write_json(policy_config_path(policy), {**settings, "steps": int(model.num_timesteps),
                                            "wall_s_last_call": round(time.perf_counter() - t0, 1)})
    return policy


def _resume_point(out: Path, policy: Path) -> tuple[Path | None, int]:
    """(the newest saved model, its steps): the latest checkpoint or OUT/policy.zip (with its json's steps),
    whichever has more steps; (None, 0) for a new folder."""
    ckpt, done = latest_checkpoint(out / "checkpoints")
    meta = policy_config_path(policy)
    if policy.is_file() and meta.is_file():
        try:
            saved = int(json.loads(meta.read_text())["steps"])
        except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError) as e:
            raise SogmError(f"not a policy's settings file ({type(e).__name__}: {e})", meta) from None
        if saved >= done:
            return policy, saved
    return ckpt, done


def _trim_log(log: Path, steps: int) -> None:
    """Keep the episode log's lines up to `steps` (a resumed run counts on from there)."""
    if not log.exists():
        return
    kept = [line for line in log.read_text().splitlines(keepends=True)
            if line.strip() and _logged_steps(line) <= steps]
    write_text(log, "".join(kept))


def _logged_steps(line: str) -> int:
    try:
        return int(json.loads(line)["steps"])
    except (json.JSONDecodeError, KeyError, TypeError, ValueError):
        return 1 << 62  # a line cut off by a stopped run: dropped


def _record(path: Path, settings: dict) -> None:
    """Write a training folder's settings, refusing to resume a folder trained with other ones (settings added
    to EnvConfig since the folder was trained read as their defaults)."""
    settings = json.loads(json.dumps(settings))
    if path.exists():
        try:
            old = json.loads(path.read_text())
            old = {**old, "env": json.loads(json.dumps(as_settings(env_from_settings(old["env"], path))))}
        except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, AttributeError) as e:
            raise SogmError(f"corrupt training settings ({type(e).__name__}: {e})", path) from None
        if old != settings:
            raise SogmError("this folder was trained with other settings; choose a new --out or delete it", path)
    write_json(path, settings)
