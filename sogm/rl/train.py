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
from sogm.core.io import write_json
from sogm.core.settings import apply_settings, as_settings
from sogm.rl.config import EnvConfig
from sogm.rl.env import make_vec_env


@dataclass(frozen=True)
class PPOConfig:
    """stable-baselines3 PPO settings (its defaults, with a larger network and rollout for a 365+ input)."""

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


def load_policy(path: str | Path):
    """(SB3 PPO model, EnvConfig) of a policy file written by train (its json beside it)."""
    from stable_baselines3 import PPO  # slow to import

    path = Path(path)
    if not path.is_file():
        raise SogmError("no such policy file", path)
    meta_path = policy_config_path(path)
    if not meta_path.is_file():
        raise SogmError(f"the policy has no {meta_path.name} beside it (its environment's settings)", path)
    try:
        meta = json.loads(meta_path.read_text())
        cfg = apply_settings(EnvConfig(), meta["env"], meta_path)
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise SogmError(f"not a policy's settings file ({e})", meta_path) from None
    try:
        model = PPO.load(str(path), device="cpu")
    except Exception as e:  # a truncated or foreign zip: SB3 raises anything from zipfile, pickle or torch
        raise SogmError(f"not a stable-baselines3 policy ({type(e).__name__}: {e})", path) from None
    return model, cfg


def latest_checkpoint(folder: Path) -> tuple[Path | None, int]:
    best, steps = None, 0
    for p in Path(folder).glob("ppo_*_steps.zip"):
        m = re.fullmatch(r"ppo_(\d+)_steps\.zip", p.name)
        if m and int(m.group(1)) >= steps:
            best, steps = p, int(m.group(1))
    return best, steps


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
                                           "episode": list(info["episode"]), "terms": info["reward_terms"],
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
    same folder resumes from its latest checkpoint; one with other settings is refused."""
    import torch  # slow to import
    from stable_baselines3 import PPO

    ppo = ppo or PPOConfig()
    if steps < 1 or checkpoint_every < 1:
        raise SogmError(f"steps and checkpoint_every must be >= 1, got {steps}, {checkpoint_every}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    settings = {"env": as_settings(cfg), "ppo": asdict(ppo)}
    _record(out / "settings.json", settings)
    torch.set_num_threads(1)
    venv = make_vec_env(cfg, ppo.envs, ppo.seed)
    ckpt, done = latest_checkpoint(out / "checkpoints")
    if ckpt is not None:
        model = PPO.load(str(ckpt), env=venv, device="cpu", tensorboard_log=str(out / "tb"))
    else:
        model = PPO("MlpPolicy", venv, n_steps=ppo.n_steps, batch_size=ppo.batch_size, n_epochs=ppo.n_epochs,
                    learning_rate=ppo.learning_rate, gamma=ppo.gamma, gae_lambda=ppo.gae_lambda,
                    clip_range=ppo.clip_range, ent_coef=ppo.ent_coef, seed=ppo.seed, device="cpu", verbose=0,
                    policy_kwargs={"net_arch": list(ppo.net_arch)}, tensorboard_log=str(out / "tb"))
    t0 = time.perf_counter()
    if done < steps:
        model.learn(steps - done, callback=_callbacks(out, checkpoint_every, ppo.envs, steps, done, progress),
                    reset_num_timesteps=ckpt is None, tb_log_name="ppo")
    venv.close()
    policy = out / "policy.zip"
    model.save(str(policy))
    write_json(policy_config_path(policy), {**settings, "steps": int(model.num_timesteps),
                                            "wall_s_last_call": round(time.perf_counter() - t0, 1)})
    return policy


def _record(path: Path, settings: dict) -> None:
    """Write a training folder's settings, refusing to resume a folder trained with other ones."""
    settings = json.loads(json.dumps(settings))
    if path.exists() and json.loads(path.read_text()) != settings:
        raise SogmError("this folder was trained with other settings; choose a new --out or delete it", path)
    write_json(path, settings)
