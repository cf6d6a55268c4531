"""Soft Actor-Critic for the original agent (paper §3.2, §4.1), laid out like CleanRL's
sac_continuous_action.py: `Args`, networks, then one training loop. CPU only, automatic entropy tuning.

Exploration aids (method decisions §2b; a plain SAC probe had 0% success after 80k steps):

1. Demonstrations. Before training, each environment worker runs the scripted policy
   (`service.agent.scripted`) once cleanly and `demo_noisy_passes` times with Gaussian action noise on
   every training scene. With `approach_choice` (the default) the demonstrator first chooses each scene's
   cutting approach around v_b1 by clearance and reachability (`scripted.choose_approach`, once per scene,
   cached in the worker; method decisions §2c); without it, every scene gets the fixed -x approach of T_k
   that the v1 actor (models/actor-v1.pt) was trained with. All these transitions fill a separate demo
   buffer; each update batch draws `demo_ratio` of its samples from it and the rest from the agent's own replay buffer.
2. Behaviour-cloning warm start: `bc_steps` actor updates of mean-squared error between tanh(mean) and
   the scripted action on every demo state (noisy passes included, labelled with the scripted action at
   that state, so the clone also learns to recover from off-path states), with the log-std fitted to
   log(bc_std) so that the first online episodes explore without losing the last step's precision; the
   entropy target is then the clone's own entropy (`target_entropy`). Then `critic_warmup_steps`
   critic-only TD updates on the demo buffer, so the first online actions come from a competent policy
   and a critic that already values them.
3. A BC term in the actor loss, as in TD3+BC (Fujimoto & Gu 2021): actor loss =
   q_weight * (alpha log pi - Q) / mean|Q| + bc_weight * |tanh(mean(s)) - a_expert(s)|^2. The scripted
   policy is a function of the observation and the scene's chosen approach, so every stored transition
   (demo or online) carries its action a_expert(s) as a label (DAgger-style: the states the agent itself
   visits get expert labels too). With the paper's 20-D observation the approach is not implied by what the
   actor sees, so the labels of one observation differ between scenes and the clone learns their average
   (docs/agent-v2.md §4); `obs_extension="approach"` appends the scene's chosen approach to the observation
   (`service.agent.extension`, the same memoised choice the labels use), so that the labels become a function
   of what the actor sees (§7).
   Optionally (`bc_q_filter`, Nair et al. 2018) the term applies only where the critic rates the expert's
   action above the actor's own. Without the BC term the first few hundred actor updates against a young
   critic undid the warm start (training success 100% -> 0% on a 10-scene probe; the Q-filter did not
   help: the actor exploits the critic's errors, so the critic "prefers" it on 95% of the states).

The agent is always judged on its own: the evaluations (curve.csv) and the shipped actor run the actor
alone through `service.agent.rollout.PolicyRollout`, the contract checker judging every plan.

Parallelism: two environment worker processes (one PyBullet client each, multiprocessing pipes) step
while the learner updates: each iteration sends one action to every worker, runs
`updates_per_step * num_envs` gradient updates, then collects the transitions. Evaluations run in the
workers too (each takes half the scenes).

Rewards enter the critic multiplied by `reward_scale` (the environment's reward is the paper's, with
-100 penalties and a +50 success bonus; scaled by 0.1 the soft Q-values stay within a few tens).

Outputs under `runs/train/<run>/`: `ckpt-XXXXX.pt` every `checkpoint_every` episodes (everything needed
to resume: networks, optimisers, entropy coefficient, counters, RNG states; the replay buffers go to
`replay.pt`, overwritten at each checkpoint), `curve.csv` / `curve.png` (success on seeded subsets of
test-simple and test-complex every `eval_every` checkpoints, like the paper's Figure 4a), `train.log`
(progress lines), `best-actor.pt`/`.json` (the actor of the evaluation with the best validation score:
success on a seeded subset of `train` plus `experience`, so that test scenes do not choose the model).
"""
from __future__ import annotations

import csv
import json
import math
import multiprocessing as mp
import random
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from service.agent.observation import ACT_DIM, OBS_DIM, obs_dim
from service.agent.policy import Actor, ActorPolicy, save_actor
from service.agent.extension import chosen_approach
from service.agent.scripted import AIMS, Approach, scripted_action


@dataclass
class Args:
    run: str = "sac"
    """run name: outputs go to `runs/train/<run>/`"""
    seed: int = 1
    """seed of everything (networks, sampling, environments, evaluation subsets)"""
    episodes: int = 6000
    """online training episodes (the paper trained 6000)"""
    scenes: str = "data/scenes/train"
    """training scenes"""
    eval_sets: tuple[str, ...] = ("data/scenes/test-simple", "data/scenes/test-complex")
    """scene directories of the learning curve (the paper's Figure 4a)"""
    val_sets: tuple[str, ...] = ("data/scenes/train", "data/scenes/experience")
    """scene directories that choose `best-actor.pt` (not the test sets)"""
    eval_scenes: int = 20
    """scenes per set per evaluation (a seeded subset, the same at every evaluation)"""
    eval_budget_s: float = 10.0
    """planning budget per scene during training evaluations (generous: the machine is shared)"""
    max_steps: int = 50
    """episode length (steps, rejected moves included)"""
    num_envs: int = 2
    """environment worker processes"""
    buffer_size: int = 1_000_000
    """replay buffer capacity (transitions)"""
    gamma: float = 0.99
    """discount factor"""
    tau: float = 0.005
    """target network smoothing coefficient"""
    batch_size: int = 128
    """update batch size"""
    hidden: tuple[int, ...] = (256, 256)
    """hidden layer widths of actor and critics"""
    policy_lr: float = 3e-4
    """actor learning rate"""
    q_lr: float = 1e-3
    """critic learning rate"""
    policy_frequency: int = 2
    """actor (and entropy) update every this many critic updates (delayed, as TD3 / CleanRL)"""
    target_network_frequency: int = 1
    """target network update every this many critic updates"""
    alpha: float = 0.01
    """initial entropy coefficient"""
    autotune: bool = True
    """automatic entropy tuning toward target_entropy"""
    target_entropy: float = float("nan")
    """entropy target; nan: the BC-initialised actor's mean entropy on the demo states (CleanRL's -|A|
    would ask for std ~0.1 per dimension, noise that spoils the 2 cm / 8.6 deg precision of the last step)"""
    reward_scale: float = 0.1
    """rewards are multiplied by this before entering the critic"""
    updates_per_step: float = 0.5
    """gradient updates per environment step"""
    learning_starts: int = 0
    """online steps before updates start (demos make a random warm-up unnecessary)"""
    demo_noisy_passes: int = 1
    """noisy scripted passes over the training scenes (after one clean pass)"""
    demo_noise: float = 0.3
    """std of the Gaussian noise added to the scripted actions in noisy passes"""
    approach_choice: bool = True
    """the demonstrator chooses each scene's cutting approach (scripted.choose_approach); off: the fixed -x
    approach of T_k (the v1 actor's run, models/actor-v1.pt)"""
    obs_extension: str = "none"
    """per-scene observation extension beyond the paper's 20-D (`service.agent.extension`): "none", "fan" (the
    clearance fan, docs/agent-v2.md §4, §6) or "approach" (the demonstrator's chosen approach, §7)"""
    demo_ratio: float = 0.25
    """share of every update batch drawn from the demo buffer"""
    bc_steps: int = 5000
    """behaviour-cloning warm-start steps of the actor on the demo states"""
    bc_std: float = 0.05
    """std (pre-tanh) the BC warm start fits the actor's log-std to (exploration noise of the first episodes)"""
    critic_warmup_steps: int = 1000
    """critic-only TD steps on the demo buffer after the BC warm start"""
    bc_weight: float = 1.0
    """weight of the BC term in the actor loss (0: plain SAC actor loss)"""
    q_weight: float = 0.3
    """with BC on: weight of the SAC term (alpha log pi - Q) in the actor loss, divided by the batch's mean |Q|"""
    bc_q_filter: bool = False
    """apply the BC term only where the critic rates the expert's action above the actor's (Nair et al.)"""
    checkpoint_every: int = 200
    """episodes between checkpoints"""
    eval_every: int = 3
    """checkpoints between evaluations"""
    log_every_s: float = 30.0
    """seconds between progress lines"""
    torch_threads: int = 1
    """torch threads of the learner (the workers use one core's worth between them)"""
    extra: dict = field(default_factory=dict)
    """free-form notes recorded in checkpoints"""


# -- networks ---------------------------------------------------------------------------------------------

class SoftQNetwork(nn.Module):
    def __init__(self, hidden: tuple[int, ...] = (256, 256), observation_dim: int = OBS_DIM):
        super().__init__()
        layers: list[nn.Module] = []
        width = observation_dim + ACT_DIM
        for h in hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        layers.append(nn.Linear(width, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([x, a], 1))


class ReplayBuffer:
    """Ring buffer of (obs, action, reward, next_obs, done, expert) in NumPy; `done` = terminated (truncation
    bootstraps); `expert` = the scripted policy's action at obs (the BC label)."""

    def __init__(self, capacity: int, observation_dim: int = OBS_DIM):
        self.capacity = int(capacity)
        self.obs = np.zeros((self.capacity, observation_dim), np.float32)
        self.next_obs = np.zeros((self.capacity, observation_dim), np.float32)
        self.act = np.zeros((self.capacity, ACT_DIM), np.float32)
        self.rew = np.zeros((self.capacity, 1), np.float32)
        self.done = np.zeros((self.capacity, 1), np.float32)
        self.expert = np.zeros((self.capacity, ACT_DIM), np.float32)
        self.pos, self.size = 0, 0

    FIELDS = ("obs", "act", "rew", "next_obs", "done", "expert")

    def add(self, obs, act, rew, next_obs, done, expert) -> None:
        i = self.pos
        self.obs[i], self.act[i], self.rew[i], self.next_obs[i], self.done[i] = obs, act, rew, next_obs, done
        self.expert[i] = expert
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def add_batch(self, b: dict) -> None:
        for row in zip(*(b[k] for k in self.FIELDS)):
            self.add(*row)

    def sample(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
        idx = rng.integers(0, self.size, n)
        return tuple(getattr(self, k)[idx] for k in self.FIELDS)

    def state(self) -> dict:
        s = slice(0, self.size)
        return {k: getattr(self, k)[s] for k in self.FIELDS} | {"pos": self.pos, "capacity": self.capacity}

    @classmethod
    def from_state(cls, st: dict, capacity: int | None = None) -> "ReplayBuffer":
        buf = cls(capacity or st["capacity"], st["obs"].shape[1])
        n = len(st["obs"])
        for k in cls.FIELDS:
            getattr(buf, k)[:n] = st[k]
        buf.size, buf.pos = n, int(st["pos"]) % buf.capacity
        return buf


# -- environment workers ------------------------------------------------------------------------------------

def _run_episode(env, policy_fn, expert_fn, options=None) -> tuple[dict, bool, int]:
    """One episode with `policy_fn(obs) -> action`, labelled with `expert_fn(obs)`; returns (transitions,
    success, steps)."""
    obs, _ = env.reset(options=options)
    rows = {k: [] for k in ReplayBuffer.FIELDS}
    while True:
        a = np.clip(np.asarray(policy_fn(obs), np.float32), -1.0, 1.0)
        expert = expert_fn(obs)
        nobs, r, term, trunc, _ = env.step(a)
        for k, v in zip(ReplayBuffer.FIELDS, (obs, a, r, nobs, float(term), expert)):
            rows[k].append(v)
        obs = nobs
        if term or trunc:
            return {k: np.asarray(v, np.float32) for k, v in rows.items()}, bool(term), len(rows["rew"])


def _worker(rank: int, conn, scenes_dir: str, seed: int, max_steps: int, approach_choice: bool = True,
            obs_extension: str = "none") -> None:
    """Environment process: answers ("step", a), ("obs", None), ("demos", spec), ("eval", spec), ("close", None).

    Episodes reset automatically: a step that ends one reports it in "episode" and the next episode's
    first observation in "obs_after". The expert labels come from the scripted policy with the current
    scene's approach, chosen on the scene's first episode in this worker and kept."""
    torch.set_num_threads(1)
    from service.agent.env import PickEnv, load_scenes

    env = PickEnv(load_scenes(scenes_dir), seed=seed + 1000 * rank, max_steps=max_steps, obs_extension=obs_extension)
    rng = np.random.default_rng(seed + 1000 * rank + 1)
    approaches: dict[str, Approach] = {}

    def approach() -> Approach:
        if env.scene.id not in approaches:
            # the same (memoised) choice as the "approach" extension's; its dry runs are DRY_STEPS long. Without
            # that extension the observation is taken in T_k and cannot say where an aim point is: aim at k only
            aims = AIMS if obs_extension == "approach" else AIMS[:1]
            approaches[env.scene.id] = chosen_approach(env.world, env.frame, aims=aims) if approach_choice else Approach()
        return approaches[env.scene.id]

    def expert(o: np.ndarray) -> np.ndarray:
        return scripted_action(o, approach())

    obs, _ = env.reset()
    ep_ret, ep_len = 0.0, 0
    while True:
        cmd, arg = conn.recv()
        if cmd == "step":
            label = expert(obs)
            nobs, r, term, trunc, info = env.step(arg)
            ep_ret += r
            ep_len += 1
            out = {"obs": obs, "next_obs": nobs, "rew": r, "done": float(term), "episode": None,
                   "expert": label}
            if term or trunc:
                out["episode"] = {"return": ep_ret, "length": ep_len, "success": bool(term),
                                  "scene_id": info["scene_id"]}
                nobs, _ = env.reset()
                ep_ret, ep_len = 0.0, 0
            obs = nobs
            out["obs_after"] = obs
            conn.send(out)
        elif cmd == "obs":
            conn.send(obs)
        elif cmd == "demos":
            batches, successes = [], []
            for n, i in enumerate(arg["scenes"]):
                if rank == 0 and n % 100 == 0:
                    # the passes take minutes on a large pool: show the first worker's (the shards are of one size)
                    print(f"demos: worker 0 at scene {n}/{len(arg['scenes'])}", file=sys.stderr, flush=True)
                for p in range(arg["passes"]):
                    noise = 0.0 if p == 0 else arg["noise"]

                    def fn(o, noise=noise):
                        a = expert(o)
                        return a + noise * rng.standard_normal(ACT_DIM) if noise else a
                    b, ok, _ = _run_episode(env, fn, expert, {"scene": i})
                    batches.append(b)
                    if p == 0:
                        successes.append((env.scenes[i].id, ok))
            merged = {k: np.concatenate([b[k] for b in batches]) for k in batches[0]}
            thetas = [approaches[env.scenes[i].id].theta for i in arg["scenes"]]
            conn.send({"batch": merged, "clean": successes, "thetas": thetas})
            obs, _ = env.reset()
            ep_ret, ep_len = 0.0, 0
        elif cmd == "eval":
            conn.send(_evaluate(arg))
        elif cmd == "close":
            env.close()
            conn.close()
            return


def _evaluate(spec: dict) -> list[dict]:
    """Plan every scene of spec["scenes"] (paths) with the actor alone and judge it with the contract checker."""
    from service.agent.rollout import PolicyRollout, policy_chooser
    from service.scene.models import load_scene
    from service.sim.checker import check_plan
    from service.sim.world import PLANNING

    actor = Actor(spec["obs_dim"], ACT_DIM, tuple(spec["hidden"]), spec["obs_extension"])
    actor.load_state_dict(spec["state_dict"])
    policy = ActorPolicy(actor)
    rollout = PolicyRollout(policy_chooser(policy), "original", spec["max_steps"],
                            obs_extension=policy.obs_extension)
    out = []
    for tag, path in spec["scenes"]:
        scene = load_scene(path)
        with PLANNING.build(scene) as world:
            plan = rollout.run(scene, world, spec["budget_s"], seed=spec["seed"])
        ok = plan.success and check_plan(scene, plan.joint_path).success
        out.append({"set": tag, "scene_id": scene.id, "success": bool(ok), "steps": plan.steps})
    return out


class Workers:
    """The environment processes (spawned: no simulator state or threads are forked)."""

    def __init__(self, n: int, scenes_dir: str, seed: int, max_steps: int, approach_choice: bool = True,
                 obs_extension: str = "none"):
        ctx = mp.get_context("spawn")
        self.conns, self.procs = [], []
        for rank in range(n):
            parent, child = ctx.Pipe()
            p = ctx.Process(target=_worker, daemon=True,
                            args=(rank, child, scenes_dir, seed, max_steps, approach_choice, obs_extension))
            p.start()
            child.close()
            self.conns.append(parent)
            self.procs.append(p)

    def send(self, cmds: list[tuple]) -> None:
        for c, cmd in zip(self.conns, cmds):
            c.send(cmd)

    def recv(self) -> list:
        return [c.recv() for c in self.conns]

    def close(self) -> None:
        for c in self.conns:
            try:
                c.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for p in self.procs:
            p.join(timeout=10)
            if p.is_alive():
                p.terminate()


# -- bookkeeping --------------------------------------------------------------------------------------------

def _subset(directory: str, n: int, seed: int) -> list[str]:
    files = sorted(str(p) for p in Path(directory).glob("*.json"))
    rng = random.Random(f"{seed}:{directory}")
    return sorted(rng.sample(files, min(n, len(files))))


def _plot_curve(csv_path: Path, png_path: Path, set_names: Sequence[str]) -> None:
    """The curve's "simple" and "complex" columns (the first two `eval_sets`) are labelled with `set_names`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader(csv_path.open()))
    if not rows:
        return
    ep = [int(r["episodes"]) for r in rows]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    curves = [(key, f"original agent, {name}") for key, name in zip(("simple", "complex"), set_names)]
    for key, label in [*curves, ("train_recent", "training episodes (last 200)")]:
        ys = [float(r[key]) if r.get(key) not in (None, "") else math.nan for r in rows]
        ax.plot(ep, ys, marker="o", ms=3, label=label, ls="--" if key == "train_recent" else "-")
    ax.set_xlabel("training episodes")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(png_path, dpi=120)
    plt.close(fig)


class Logger:
    def __init__(self, path: Path):
        self.f = path.open("a")

    def __call__(self, msg: str) -> None:
        line = f"{time.strftime('%H:%M:%S')} {msg}"
        print(line, flush=True)
        self.f.write(line + "\n")
        self.f.flush()


# -- training -----------------------------------------------------------------------------------------------

def train(args: Args, resume: str | None = None) -> Path:
    """Train; returns the run directory. `resume` is a checkpoint path of this or an earlier run."""
    if args.obs_extension == "approach" and not args.approach_choice:
        raise ValueError("obs_extension 'approach' observes the chosen approach: it needs approach_choice")
    observation_dim = obs_dim(args.obs_extension)
    run_dir = Path("runs/train") / args.run
    run_dir.mkdir(parents=True, exist_ok=True)
    log = Logger(run_dir / "train.log")
    torch.set_num_threads(args.torch_threads)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)

    actor = Actor(observation_dim, ACT_DIM, args.hidden, args.obs_extension)
    qf1, qf2 = SoftQNetwork(args.hidden, observation_dim), SoftQNetwork(args.hidden, observation_dim)
    qf1_target, qf2_target = SoftQNetwork(args.hidden, observation_dim), SoftQNetwork(args.hidden, observation_dim)
    qf1_target.load_state_dict(qf1.state_dict())
    qf2_target.load_state_dict(qf2.state_dict())
    q_optimizer = torch.optim.Adam(list(qf1.parameters()) + list(qf2.parameters()), lr=args.q_lr)
    actor_optimizer = torch.optim.Adam(actor.parameters(), lr=args.policy_lr)
    log_alpha = torch.tensor([math.log(args.alpha)], requires_grad=True)
    a_optimizer = torch.optim.Adam([log_alpha], lr=args.q_lr)
    alpha = log_alpha.exp().item()

    counters = {"episodes": 0, "global_step": 0, "updates": 0, "wall_s": 0.0, "best_val": -1.0,
                "recent": [], "scripted_train_success": None}
    qf_losses: list[float] = []  # every critic loss of this process (warm-up included), for summary.json
    rb = ReplayBuffer(args.buffer_size, observation_dim)
    demo_rb: ReplayBuffer | None = None
    if resume:
        ck = torch.load(resume, map_location="cpu", weights_only=False)
        actor.load_state_dict(ck["actor"])
        qf1.load_state_dict(ck["qf1"]), qf2.load_state_dict(ck["qf2"])
        qf1_target.load_state_dict(ck["qf1_target"]), qf2_target.load_state_dict(ck["qf2_target"])
        q_optimizer.load_state_dict(ck["q_optimizer"]), actor_optimizer.load_state_dict(ck["actor_optimizer"])
        with torch.no_grad():
            log_alpha.copy_(ck["log_alpha"])
        a_optimizer.load_state_dict(ck["a_optimizer"])
        alpha = log_alpha.exp().item()
        counters.update(ck["counters"])
        if math.isnan(args.target_entropy):
            args.target_entropy = float(ck["args"]["target_entropy"])
        rng = np.random.default_rng()
        rng.bit_generator.state = ck["rng"]
        torch.set_rng_state(ck["torch_rng"])
        replay = Path(resume).parent / "replay.pt"
        if replay.exists():
            st = torch.load(replay, map_location="cpu", weights_only=False)
            rb = ReplayBuffer.from_state(st["online"], args.buffer_size)
            demo_rb = ReplayBuffer.from_state(st["demo"])
        log(f"resumed {resume}: episodes {counters['episodes']}, steps {counters['global_step']}, "
            f"replay {rb.size} + demos {demo_rb.size if demo_rb else 0}")
    (run_dir / "args.json").write_text(json.dumps(asdict(args), indent=2) + "\n")

    workers = Workers(args.num_envs, args.scenes, args.seed + counters["episodes"], args.max_steps,
                      args.approach_choice, args.obs_extension)
    t_start = time.monotonic()
    wall0 = counters["wall_s"]

    def wall() -> float:
        return wall0 + time.monotonic() - t_start

    try:
        # -- demonstrations (aid 1) and BC warm start (aid 2) --------------------------------------------
        if demo_rb is None:
            n_scenes = len(list(Path(args.scenes).glob("*.json")))
            shards = [list(range(r, n_scenes, args.num_envs)) for r in range(args.num_envs)]
            workers.send([("demos", {"scenes": s, "passes": 1 + args.demo_noisy_passes, "noise": args.demo_noise})
                          for s in shards])
            res = workers.recv()
            demo = {k: np.concatenate([r["batch"][k] for r in res]) for k in res[0]["batch"]}
            clean = [ok for r in res for _, ok in r["clean"]]
            counters["scripted_train_success"] = float(np.mean(clean))
            demo_rb = ReplayBuffer(len(demo["rew"]), observation_dim)
            demo_rb.add_batch(demo)
            bc_obs, bc_act = torch.as_tensor(demo["obs"]), torch.as_tensor(demo["expert"])
            thetas = np.degrees(np.abs([t for r in res for t in r["thetas"]]))
            log(f"demos: {demo_rb.size} transitions; scripted policy (clean pass) succeeded on "
                f"{sum(clean)}/{len(clean)} training scenes ({100 * np.mean(clean):.1f}%) ({wall():.0f}s); "
                f"approach {'chosen' if args.approach_choice else 'fixed'}: |theta| median {np.median(thetas):.0f} "
                f"deg, > 0 on {int(np.sum(thetas > 0.5))}/{len(thetas)} scenes")
            for i in range(0 if resume else args.bc_steps):
                idx = torch.randint(0, len(bc_obs), (args.batch_size,))
                mean, log_std = actor(bc_obs[idx])
                loss = F.mse_loss(torch.tanh(mean), bc_act[idx]) + (log_std - math.log(args.bc_std)).pow(2).mean()
                actor_optimizer.zero_grad()
                loss.backward()
                actor_optimizer.step()
                if i % 1000 == 0 or i == args.bc_steps - 1:
                    log(f"bc step {i}: loss {loss.item():.4f}")
            if math.isnan(args.target_entropy):
                with torch.no_grad():
                    _, logp, _ = actor.get_action(bc_obs[:4096])
                args.target_entropy = float(-logp.mean())
                log(f"target entropy set to the BC actor's mean entropy on demo states: {args.target_entropy:.2f}")
            (run_dir / "args.json").write_text(json.dumps(asdict(args), indent=2) + "\n")

        def sample_batch(n: int):
            n_demo = int(round(n * args.demo_ratio)) if demo_rb is not None and demo_rb.size else 0
            if rb.size == 0:
                n_demo = n
            parts = [demo_rb.sample(n_demo, rng)] if n_demo else []
            if n - n_demo:
                parts.append(rb.sample(n - n_demo, rng))
            cat = [torch.as_tensor(np.concatenate(x)) for x in zip(*parts)]
            return (*cat, n_demo)

        def update_critic(obs, act, rew, nobs, done, *_) -> float:
            with torch.no_grad():
                next_a, next_logp, _ = actor.get_action(nobs)
                q_next = torch.min(qf1_target(nobs, next_a), qf2_target(nobs, next_a)) - alpha * next_logp
                target = args.reward_scale * rew + (1 - done) * args.gamma * q_next
            loss = F.mse_loss(qf1(obs, act), target) + F.mse_loss(qf2(obs, act), target)
            q_optimizer.zero_grad()
            loss.backward()
            q_optimizer.step()
            qf_losses.append(loss.item())
            return qf_losses[-1]

        def soft_update() -> None:
            with torch.no_grad():
                for net, tgt in ((qf1, qf1_target), (qf2, qf2_target)):
                    for p, tp in zip(net.parameters(), tgt.parameters()):
                        tp.mul_(1 - args.tau).add_(args.tau * p)

        stats = {"qf_loss": math.nan, "actor_loss": math.nan, "bc_loss": math.nan, "bc_share": math.nan}

        def update() -> None:
            nonlocal alpha
            obs, act, rew, nobs, done, expert, n_demo = sample_batch(args.batch_size)
            stats["qf_loss"] = update_critic(obs, act, rew, nobs, done)
            counters["updates"] += 1
            if counters["updates"] % args.policy_frequency == 0:
                for _ in range(args.policy_frequency):
                    pi, logp, _ = actor.get_action(obs)
                    q_pi = torch.min(qf1(obs, pi), qf2(obs, pi))
                    loss = (alpha * logp - q_pi).mean()
                    if args.bc_weight > 0:
                        # aid 3: behaviour cloning toward the scripted policy's action, the SAC term scaled
                        # by q_weight / mean|Q| (TD3+BC), optionally only where the critic prefers the expert
                        loss = args.q_weight * loss / q_pi.abs().mean().detach().clamp(min=1e-3)
                        mean, _ = actor(obs)
                        if args.bc_q_filter:
                            with torch.no_grad():
                                better = (torch.min(qf1(obs, expert), qf2(obs, expert)) > q_pi).float()
                        else:
                            better = torch.ones_like(q_pi)
                        bc = ((torch.tanh(mean) - expert).pow(2).sum(1, keepdim=True) * better).mean()
                        loss = loss + args.bc_weight * bc
                        stats["bc_loss"], stats["bc_share"] = bc.item(), better.mean().item()
                    actor_optimizer.zero_grad()
                    loss.backward()
                    actor_optimizer.step()
                    stats["actor_loss"] = loss.item()
                    if args.autotune:
                        with torch.no_grad():
                            _, logp, _ = actor.get_action(obs)
                        a_loss = (-log_alpha.exp() * (logp + args.target_entropy)).mean()
                        a_optimizer.zero_grad()
                        a_loss.backward()
                        a_optimizer.step()
                        alpha = log_alpha.exp().item()
            if counters["updates"] % args.target_network_frequency == 0:
                soft_update()

        if counters["global_step"] == 0 and not resume:
            for i in range(args.critic_warmup_steps):
                loss = update_critic(*(torch.as_tensor(x) for x in demo_rb.sample(args.batch_size, rng)))
                soft_update()
                if i % 1000 == 0 or i == args.critic_warmup_steps - 1:
                    log(f"critic warm-up step {i}: td loss {loss:.4f}")

        # -- evaluation and checkpoints ---------------------------------------------------------------------
        def tag(role: str, d: str) -> str:
            """By role as well as by set: a directory may be both a curve set and a validation set."""
            return f"{role}:{Path(d).name}"

        eval_files = [(tag("eval", d), f) for d in args.eval_sets for f in _subset(d, args.eval_scenes, args.seed)]
        val_files = [(tag("val", d), f) for d in args.val_sets for f in _subset(d, args.eval_scenes, args.seed + 1)]
        curve_path = run_dir / "curve.csv"
        fields = ["episodes", "env_steps", "updates", "wall_s", "simple", "complex", "val", "train_recent",
                  "alpha"]
        if not curve_path.exists():
            with curve_path.open("w", newline="") as f:
                csv.DictWriter(f, fields).writeheader()

        def evaluate() -> dict:
            files = eval_files + val_files
            spec = {"hidden": list(args.hidden), "obs_dim": observation_dim, "obs_extension": args.obs_extension,
                    "max_steps": args.max_steps, "budget_s": args.eval_budget_s,
                    "seed": args.seed, "state_dict": {k: v.clone() for k, v in actor.state_dict().items()}}
            workers.send([("eval", spec | {"scenes": files[r::args.num_envs]}) for r in range(args.num_envs)])
            rows = [row for part in workers.recv() for row in part]
            by = {}
            for row in rows:
                by.setdefault(row["set"], []).append(row["success"])
            rate = {k: float(np.mean(v)) for k, v in by.items()}
            simple = rate.get(tag("eval", args.eval_sets[0]), math.nan)
            complex_ = rate.get(tag("eval", args.eval_sets[1]), math.nan) if len(args.eval_sets) > 1 else math.nan
            val = float(np.mean([rate[tag("val", d)] for d in args.val_sets if tag("val", d) in rate]))
            return {"simple": simple, "complex": complex_, "val": val}

        def curve_point() -> None:
            """Evaluate the current actor, append a curve row, keep it as best-actor if validation improved."""
            ep = counters["episodes"]
            t = time.monotonic()
            res = evaluate()
            recent = counters["recent"][-200:]
            row = {"episodes": ep, "env_steps": counters["global_step"], "updates": counters["updates"],
                   "wall_s": round(wall(), 1), "simple": res["simple"], "complex": res["complex"],
                   "val": res["val"], "train_recent": float(np.mean(recent)) if recent else "",
                   "alpha": round(alpha, 5)}
            with curve_path.open("a", newline="") as f:
                csv.DictWriter(f, fields).writerow(row)
            _plot_curve(curve_path, run_dir / "curve.png", [Path(d).name for d in args.eval_sets])
            extra = {"episodes": ep, "env_steps": counters["global_step"], "seed": args.seed, "run": args.run,
                     "checkpoint": str(run_dir / f"ckpt-{ep:05d}.pt") if ep else None, "eval": res}
            if res["val"] > counters["best_val"]:
                counters["best_val"] = res["val"]
                save_actor(actor, run_dir / "best-actor.pt", extra | {"selected_by": "val"})
            log(f"eval @ {ep} episodes: test-simple {res['simple']:.2f}, test-complex {res['complex']:.2f}, "
                f"val {res['val']:.2f} ({time.monotonic() - t:.0f}s)")

        def checkpoint() -> None:
            ep = counters["episodes"]
            if (ep // args.checkpoint_every) % args.eval_every == 0 or ep >= args.episodes:
                curve_point()  # first, so that the checkpoint holds the best validation score so far
            counters["wall_s"] = wall()
            path = run_dir / f"ckpt-{ep:05d}.pt"
            torch.save({"actor": actor.state_dict(), "qf1": qf1.state_dict(), "qf2": qf2.state_dict(),
                        "qf1_target": qf1_target.state_dict(), "qf2_target": qf2_target.state_dict(),
                        "q_optimizer": q_optimizer.state_dict(), "actor_optimizer": actor_optimizer.state_dict(),
                        "log_alpha": log_alpha.detach().clone(), "a_optimizer": a_optimizer.state_dict(),
                        "counters": dict(counters), "args": asdict(args), "rng": rng.bit_generator.state,
                        "torch_rng": torch.get_rng_state()}, path)
            torch.save({"online": rb.state(), "demo": demo_rb.state()}, run_dir / "replay.pt")
            log(f"checkpoint {path}")

        # -- the online loop -----------------------------------------------------------------------------
        if counters["episodes"] == 0:
            curve_point()  # the warm-started actor before any online episode: what SAC adds is measured from here
        workers.send([("obs", None)] * args.num_envs)
        obs = np.stack(workers.recv())
        last_log = time.monotonic()
        step0 = counters["global_step"]
        owed = 0.0
        while counters["episodes"] < args.episodes:
            with torch.no_grad():
                act, _, _ = actor.get_action(torch.as_tensor(obs))
            act = act.numpy()
            workers.send([("step", a) for a in act])
            if counters["global_step"] >= args.learning_starts:
                owed += args.updates_per_step * args.num_envs
                while owed >= 1.0:
                    update()
                    owed -= 1.0
            new_obs = []
            for a, out in zip(act, workers.recv()):
                rb.add(out["obs"], a, out["rew"], out["next_obs"], out["done"], out["expert"])
                counters["global_step"] += 1
                new_obs.append(out["obs_after"])
                ep = out["episode"]
                if ep:
                    counters["episodes"] += 1
                    counters["recent"] = (counters["recent"] + [ep["success"]])[-200:]
                    if counters["episodes"] % args.checkpoint_every == 0:
                        checkpoint()
            obs = np.stack(new_obs)
            if time.monotonic() - last_log >= args.log_every_s:
                last_log = time.monotonic()
                recent = counters["recent"]
                log(f"ep {counters['episodes']} step {counters['global_step']} upd {counters['updates']} "
                    f"train-success(last {len(recent)}) {np.mean(recent) if recent else 0:.2f} "
                    f"qf {stats['qf_loss']:.3f} actor {stats['actor_loss']:.3f} bc {stats['bc_loss']:.3f} "
                    f"bc-share {stats['bc_share']:.2f} alpha {alpha:.4f} "
                    f"sps {(counters['global_step'] - step0) / max(time.monotonic() - t_start, 1e-9):.1f} "
                    f"wall {wall():.0f}s")
        if counters["episodes"] % args.checkpoint_every:
            checkpoint()
        save_actor(actor, run_dir / "final-actor.pt",
                   {"episodes": counters["episodes"], "env_steps": counters["global_step"], "seed": args.seed,
                    "run": args.run})
        counters["wall_s"] = wall()
        n = max(1, min(50, len(qf_losses) // 4))
        (run_dir / "summary.json").write_text(json.dumps(
            {k: v for k, v in counters.items() if k != "recent"}
            | {"qf_loss_first": float(np.mean(qf_losses[:n])) if qf_losses else None,
               "qf_loss_last": float(np.mean(qf_losses[-n:])) if qf_losses else None,
               "args": asdict(args)}, indent=2) + "\n")
        log(f"done: {counters['episodes']} episodes, {counters['global_step']} steps, {wall():.0f}s")
    finally:
        workers.close()
    return run_dir


def export(checkpoint: str, out: str = "models/actor.pt") -> tuple[Path, Path]:
    """Write the actor of a training checkpoint (ckpt-*.pt) or of an exported actor (*-actor.pt) as a
    shipped model: `out` (weights) and its `.json` (architecture and provenance)."""
    ck = torch.load(checkpoint, map_location="cpu", weights_only=False)
    if "actor" in ck:
        hidden = tuple(ck["args"]["hidden"])
        extension = ck["args"].get("obs_extension") or ("fan" if ck["args"].get("fan") else "none")
        actor = Actor(obs_dim(extension), ACT_DIM, hidden, extension)
        actor.load_state_dict(ck["actor"])
        c = ck["counters"]
        extra = {"episodes": c["episodes"], "env_steps": c["global_step"], "seed": ck["args"]["seed"],
                 "run": ck["args"]["run"], "checkpoint": str(checkpoint)}
    else:
        meta = json.loads(Path(checkpoint).with_suffix(".json").read_text())
        actor = Actor(int(meta["obs_dim"]), int(meta["act_dim"]), tuple(meta["hidden"]), meta.get("obs_extension"))
        actor.load_state_dict(ck)
        extra = {k: v for k, v in meta.items() if k not in actor.config()}
    return save_actor(actor, out, extra)
