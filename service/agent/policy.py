"""The original agent's actor network and its inference wrapper (no trainer, no simulator needed).

A shipped actor is two files: `<name>.pt` (the `Actor`'s `state_dict`, weights only, loadable with
`torch.load(..., weights_only=True)`) and `<name>.json` (architecture and the observation/action
conventions it was trained with). `load_actor("models/actor.pt")` rebuilds it:

    policy = load_actor("models/actor.pt")
    action = policy.act(obs)                       # deterministic: tanh(mean), (7,) float32
    action = policy.act(obs, deterministic=False, rng=np.random.default_rng(0))   # a seeded sample

The actor is CleanRL's tanh-squashed Gaussian (sac_continuous_action.py) with action scale 1: every action
component lies in [-1, 1]; `service.agent.observation.action_to_world` clips dp and normalises the
quaternion part. Observations come from `service.agent.observation.observe`, already scaled to [-1, 1],
so no further normalisation is applied (`"obs_norm": "none"` in the JSON).
"""
from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
import torch
from torch import nn

from service.agent import observation as ob

DEFAULT_MODEL = "models/actor.pt"
REPO_ROOT = Path(__file__).resolve().parents[2]
LOG_STD_MIN = -5.0
LOG_STD_MAX = 2.0
FORMAT = "pickbrain.actor/1"


class Actor(nn.Module):
    """obs (B, obs_dim) -> tanh-squashed Gaussian over (B, act_dim) actions in [-1, 1]."""

    def __init__(self, obs_dim: int = ob.OBS_DIM, act_dim: int = ob.ACT_DIM, hidden: tuple[int, ...] = (256, 256),
                 obs_extension: str | None = None):
        """`obs_extension`: the per-scene extension beyond the 20-D (`service.agent.extension`); None: the one
        whose length makes `obs_dim` (actors saved before it was recorded)."""
        super().__init__()
        self.obs_dim, self.act_dim, self.hidden = obs_dim, act_dim, tuple(hidden)
        self.obs_extension = obs_extension or ob.extension_of(obs_dim)
        if ob.obs_dim(self.obs_extension) != obs_dim:
            raise ValueError(f"obs_extension {self.obs_extension!r} needs {ob.obs_dim(self.obs_extension)} inputs, "
                             f"not {obs_dim}")
        layers: list[nn.Module] = []
        width = obs_dim
        for h in hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        self.trunk = nn.Sequential(*layers)
        self.fc_mean = nn.Linear(width, act_dim)
        self.fc_logstd = nn.Linear(width, act_dim)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (mean, log_std) of the pre-tanh Gaussian; log_std squashed into [LOG_STD_MIN, LOG_STD_MAX]."""
        h = self.trunk(x)
        log_std = torch.tanh(self.fc_logstd(h))
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1)
        return self.fc_mean(h), log_std

    def get_action(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Reparameterised sample -> (action, log_prob (B, 1), deterministic action tanh(mean))."""
        mean, log_std = self(x)
        std = log_std.exp()
        normal = torch.distributions.Normal(mean, std)
        x_t = normal.rsample()
        y_t = torch.tanh(x_t)
        log_prob = normal.log_prob(x_t) - torch.log(1 - y_t.pow(2) + 1e-6)
        return y_t, log_prob.sum(1, keepdim=True), torch.tanh(mean)

    def config(self) -> dict:
        return {"format": FORMAT, "obs_dim": self.obs_dim, "obs_extension": self.obs_extension,
                "act_dim": self.act_dim, "hidden": list(self.hidden),
                "activation": "relu", "squash": "tanh", "log_std": [LOG_STD_MIN, LOG_STD_MAX], "obs_norm": "none",
                "lambda": ob.LAMBDA, "gamma": ob.GAMMA, "pos_scale": ob.POS_SCALE}


class ActorPolicy:
    """Inference wrapper: NumPy in, NumPy out, no autograd, one thread's worth of work per call."""

    def __init__(self, actor: Actor, meta: dict | None = None):
        self.actor = actor.eval()
        self.meta = meta or actor.config()
        self._layers = [(m.weight.detach().numpy().astype(np.float64), m.bias.detach().numpy().astype(np.float64))
                        for m in actor.trunk if isinstance(m, nn.Linear)]
        self._mean = (actor.fc_mean.weight.detach().numpy().astype(np.float64),
                      actor.fc_mean.bias.detach().numpy().astype(np.float64))
        self._logstd = (actor.fc_logstd.weight.detach().numpy().astype(np.float64),
                        actor.fc_logstd.bias.detach().numpy().astype(np.float64))

    @property
    def obs_extension(self) -> str:
        """The per-scene extension the actor observes beyond the 20-D (`service.agent.extension`)."""
        return self.actor.obs_extension

    def distribution(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(obs_dim,) -> (mean, std) of the pre-tanh Gaussian. Plain NumPy: a 256x256 MLP forward pass costs
        ~20 us this way against ~100 us through torch's per-call overhead."""
        h = np.asarray(obs, np.float64)
        for w, b in self._layers:
            h = np.maximum(w @ h + b, 0.0)
        mean = self._mean[0] @ h + self._mean[1]
        log_std = np.tanh(self._logstd[0] @ h + self._logstd[1])
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1)
        return mean, np.exp(log_std)

    def act(self, obs: np.ndarray, deterministic: bool = True, rng: np.random.Generator | None = None) -> np.ndarray:
        """(obs_dim,) -> (act_dim,) float32 in [-1, 1]: tanh(mean), or tanh of a sample drawn with `rng`."""
        mean, std = self.distribution(obs)
        if deterministic:
            return np.tanh(mean).astype(np.float32)
        rng = rng if rng is not None else np.random.default_rng()
        return np.tanh(mean + std * rng.standard_normal(mean.shape)).astype(np.float32)


def save_actor(actor: Actor, path: str | Path, extra: dict | None = None) -> tuple[Path, Path]:
    """Write `path` (state_dict) and `path` with `.json` (config + `extra`, e.g. provenance)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({k: v.detach().cpu() for k, v in actor.state_dict().items()}, path)
    meta = actor.config() | (extra or {})
    meta_path = path.with_suffix(".json")
    meta_path.write_text(json.dumps(meta, indent=2) + "\n")
    return path, meta_path


def load_actor(path: str | Path) -> ActorPolicy:
    """Rebuild a shipped actor from `path` (.pt weights) and its `.json`; refuses a mismatched convention."""
    path = Path(path)
    meta = json.loads(path.with_suffix(".json").read_text())
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path}: not a {FORMAT} actor")
    for key, here in (("lambda", ob.LAMBDA), ("gamma", ob.GAMMA), ("pos_scale", ob.POS_SCALE)):
        if abs(float(meta[key]) - here) > 1e-12:
            raise ValueError(f"{path}: trained with {key}={meta[key]}, this code uses {here}")
    actor = Actor(int(meta["obs_dim"]), int(meta["act_dim"]), tuple(meta["hidden"]), meta.get("obs_extension"))
    actor.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
    return ActorPolicy(actor, meta)


def resolve_model(model_path: str | Path) -> str:
    """A relative model path is looked up in the working directory, then in the repository root."""
    p = Path(model_path)
    if not p.is_absolute() and not p.exists() and (REPO_ROOT / p).exists():
        p = REPO_ROOT / p
    return str(p)


_actors: dict[str, ActorPolicy] = {}
_actors_lock = threading.Lock()


def cached_actor(model_path: str | Path = DEFAULT_MODEL) -> ActorPolicy:
    """`load_actor(resolve_model(model_path))`, loaded once per process."""
    path = resolve_model(model_path)
    with _actors_lock:
        if path not in _actors:
            _actors[path] = load_actor(path)
        return _actors[path]
