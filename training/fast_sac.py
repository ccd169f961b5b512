"""A lean SAC update for tiny networks: `FastSAC`, SB3's SAC with `train()` rewritten, same math.

For the Stage 2 nets of Table II ([16, 16], batch 256, 32 gradient steps every 32 env steps) SB3's
update costs ~5 ms of CPU per gradient step, almost all of it Python and per-tensor overhead (three
backward passes, three for-loop Adam steps, a per-tensor polyak loop, torch.distributions objects, a
replay sample converted per step). `FastSAC.train` does the same computation with fewer operations:

- the replay indices of all `gradient_steps` batches drawn at once (the same numbers, in the same
  order, as `gradient_steps` calls of `ReplayBuffer.sample`: one `np.random.randint` stream) and the
  arrays gathered and converted to torch once;
- the squashed-Gaussian sample and log-probability written out (the formulas of
  `torch.distributions.Normal` and SB3's `SquashedDiagGaussianDistribution`, the same torch RNG draws);
- for Linear/ReLU nets (Table II's) the forward and backward passes written out in numpy float32
  (`_train_numpy`: torch's per-op overhead, ~7 us an op on the 2-core VM, was most of the cost; torch's
  own tanh is kept, since near |a| = 1 an ulp moves log(1 - a^2)); other nets layer by layer in torch
  autograd (`_train_torch`, `F.linear` / `torch.relu` instead of nn.Module calls);
- the entropy coefficient's gradient set analytically (d/d log alpha of SB3's loss = -mean(log pi +
  target entropy)) instead of a third backward pass; the actor's gradient w.r.t. the actor's parameters
  only (SB3 also fills the critics' .grad, which its next zero_grad drops);
- the Adam steps as one fused kernel per optimiser (`torch._fused_adam_` called directly, as `Adam.step`
  calls it, without the wrapper's per-call Python);
- the polyak update as two `torch._foreach_*` calls (bitwise the same as SB3's `polyak_update`);
- no per-step `.item()` or logger calls: the logged means are computed once at the end;
- the stochastic action of each env step (`_sample_action`) computed the same way instead of through
  `policy.predict` (the same torch noise draw; action noise added as SB3 adds it);
- numpy's BLAS held to one thread (`threadpoolctl`; OpenBLAS threads cost ~10x on small matmuls).

Also here: `AsymmetricSACPolicy` (the actor reads the first 8 observations, the critics all of them:
`env.privileged_critic`), `actor_only` (its actor as an ordinary 8-observation SB3 zip for `afo-export`),
`fix_log_std` (`sac.fixed_log_std`) and `anchor_actor` (an actor regulariser toward a reference actor, e.g.
the warm start: `training.stage2_hil_finetune`).

Twin critics, the min over them, the target-entropy rule of alpha, gamma, tau, the target update
interval and the learning-rate schedule are SB3's. `tests/test_training_fast_sac.py` checks that one
`FastSAC.train` call gives the same losses and parameters as SB3's `SAC.train` from the same state and
seed (within 1e-6). Selected in the training YAML by `sac.fast: true` (`training.train.build_sac`);
checkpoints are ordinary SB3 SAC zips (`SAC.load` and `afo-export` read them).

n-step returns (`NStepReplayBuffer`, `n_steps` > 1) use SB3's sampler per batch and its discounts.
Falls back to SB3's `train()` for what it does not cover: gSDE, dict observations, a
features extractor other than `FlattenExtractor` or batch-norm layers.
"""

from __future__ import annotations

import math

import numpy as np
import torch as th
import torch.nn.functional as F
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import NStepReplayBuffer, ReplayBuffer
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor
from stable_baselines3.sac.policies import Actor, SACPolicy

_LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))
_LOG_STD_MIN, _LOG_STD_MAX = -20, 2          # stable_baselines3.sac.policies
_SQUASH_EPS = 1e-6                           # SquashedDiagGaussianDistribution(epsilon=1e-6)


def _layers(seq: th.nn.Module) -> list:
    """[(kind, module)] of a Sequential of Linear / ReLU layers, or None if it holds anything else."""
    out = []
    for m in (seq if isinstance(seq, th.nn.Sequential) else [seq]):
        if isinstance(m, th.nn.Linear):
            out.append(("linear", m))
        elif isinstance(m, th.nn.ReLU):
            out.append(("relu", m))
        else:
            return None
    return out


def _forward(x: th.Tensor, layers: list) -> th.Tensor:
    for kind, m in layers:
        x = F.linear(x, m.weight, m.bias) if kind == "linear" else th.relu(x)
    return x


def _lean_optimizer(opt: th.optim.Optimizer) -> None:
    """Switch an Adam to its fused (else foreach) implementation in place (same update rule)."""
    for g in opt.param_groups:
        g["foreach"] = False
        g["fused"] = True


class LeadingObservations(BaseFeaturesExtractor):
    """The first `n` entries of a flat Box observation (the actor's view in an asymmetric actor-critic)."""

    def __init__(self, observation_space, n: int = 8):
        if len(observation_space.shape) != 1 or not 0 < n <= observation_space.shape[0]:
            raise ValueError(f"LeadingObservations: need a flat Box of at least {n} entries, got {observation_space.shape}")
        super().__init__(observation_space, features_dim=n)
        self.n = n

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return observations[:, :self.n].float()


class AsymmetricSACPolicy(SACPolicy):
    """SAC policy whose actor reads only the first `actor_obs` observations (the 8 device observations)
    while the twin critics read all of them (the env's privileged extras: `env.privileged_critic`).
    Convert a trained model to an ordinary 8-observation SAC zip for `afo-export` with `actor_only`."""

    def __init__(self, *args, actor_obs: int = 8, **kwargs):
        self.actor_obs = int(actor_obs)
        super().__init__(*args, **kwargs)

    def make_actor(self, features_extractor=None) -> Actor:
        fe = LeadingObservations(self.observation_space, self.actor_obs)
        actor_kwargs = self._update_features_extractor(self.actor_kwargs, fe)
        return Actor(**actor_kwargs).to(self.device)

    def _get_constructor_parameters(self) -> dict:
        data = super()._get_constructor_parameters()
        data["actor_obs"] = self.actor_obs
        return data


def actor_only(checkpoint, out, n_obs: int = 8):
    """Write an ordinary SB3 SAC zip (`MlpPolicy`, `n_obs` observations) holding the actor of an
    `AsymmetricSACPolicy` checkpoint, bit for bit; its critics are fresh (unused: `afo-export` exports
    the deterministic actor only). Returns the output path."""
    import gymnasium as gym

    src = SAC.load(str(checkpoint), device="cpu")
    pol = src.policy
    if not isinstance(pol, AsymmetricSACPolicy) or pol.actor_obs != n_obs:
        raise ValueError(f"{checkpoint}: not an AsymmetricSACPolicy with actor_obs={n_obs}")

    class _Spaces(gym.Env):              # carries the spaces of the device contract for the constructor
        observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(n_obs,), dtype=np.float32)
        action_space = src.action_space

    dst = SAC("MlpPolicy", _Spaces(), learning_rate=src.learning_rate, gamma=src.gamma, tau=src.tau,
              buffer_size=1, learning_starts=0, ent_coef=0.005, device="cpu",
              policy_kwargs={"net_arch": {"pi": [m.out_features for m in pol.actor.latent_pi if hasattr(m, "out_features")],
                                          "qf": [m.out_features for m in pol.critic.qf0 if hasattr(m, "out_features")][:-1]},
                             "activation_fn": pol.activation_fn})
    dst.policy.actor.load_state_dict(pol.actor.state_dict(), strict=True)
    dst.num_timesteps = src.num_timesteps
    dst.save(str(out))
    return out


def _adam(opt: th.optim.Optimizer, params: list, grads: list) -> None:
    """One step of `opt` (an Adam in fused mode) with these gradients: the fused kernel called directly, as
    `Adam.step` calls it (step counts + 1, then `torch._fused_adam_`), without the optimizer wrapper's
    per-call Python (hooks, grouping, profiler records). Falls back to `opt.step()` where that differs: the
    first step (state not yet made), several groups, amsgrad / decoupled decay / maximize, or a shadowed
    `step` (training.bc.FreezeActor)."""
    for prm, gr in zip(params, grads):
        prm.grad = gr
    g = opt.param_groups[0]
    st = opt.state
    if ("step" in opt.__dict__ or len(opt.param_groups) != 1 or g.get("amsgrad") or g.get("maximize")
            or g.get("decoupled_weight_decay") or not g.get("fused") or g.get("differentiable")
            or any(not st.get(prm) for prm in params)):
        opt.step()
        return
    steps = [st[prm]["step"] for prm in params]
    th._foreach_add_(steps, 1)
    b1, b2 = g["betas"]
    th._fused_adam_(params, list(grads), [st[prm]["exp_avg"] for prm in params],
                    [st[prm]["exp_avg_sq"] for prm in params], [], steps, amsgrad=False, lr=g["lr"], beta1=b1,
                    beta2=b2, weight_decay=g["weight_decay"], eps=g["eps"], maximize=False, grad_scale=None,
                    found_inf=None)


def fix_log_std(model: SAC, value: float) -> None:
    """Pin the actor's exploration noise: the log-std head outputs `value` for every state (weights 0,
    bias `value`) and is taken out of training (requires_grad False; Adam skips parameters without a
    gradient). Why (issue 7): Eq. 10 scores the variance of the last N applied actions, so SAC's own
    exploration noise is penalised, and the cheapest way for the stochastic policy to remove it is to
    push its mean into the tanh saturation at u = 0 (or 1), which switches the assistance off; a small
    fixed noise leaves that incentive ~(sigma^2) small and keeps exploring. The deterministic policy
    (what is exported) does not use the log-std head at all."""
    head = model.actor.log_std
    with th.no_grad():
        head.weight.zero_()
        head.bias.fill_(float(value))
    head.weight.requires_grad_(False)
    head.bias.requires_grad_(False)
    if isinstance(model, FastSAC):
        model._lean = None


def anchor_actor(model: FastSAC, weight: float, reference=None) -> None:
    """Add weight * mean_batch ||tanh(mu(s)) - tanh(mu_ref(s))||^2 to the actor loss (the deterministic
    action, in SB3's [-1, 1] action space, pulled toward the reference actor's on the replay states; the
    idea of TD3+BC's behaviour term, here toward a warm start instead of the data). `reference`: an SB3
    `Actor` with the same layers (default: a frozen copy of the model's actor now, i.e. call it right after
    loading the warm start). weight 0 removes the term (the update is then SB3's again). Why (issue 7): at
    75 % the 16-step SAC improved its Eq. 7 return while the ankle RMSE, the issue's measure, got worse than
    the warm start's; the term bounds how far the policy moves from it. Needs the numpy or torch lean path
    (Linear/ReLU nets)."""
    import copy

    weight = float(weight)
    if not (math.isfinite(weight) and weight >= 0.0):
        raise ValueError(f"anchor_actor: weight must be a finite number >= 0, got {weight!r}")
    if not isinstance(model, FastSAC):
        raise TypeError("anchor_actor needs a FastSAC model (sac.fast: true)")
    if weight == 0.0:
        model._anchor = None
        return
    ref = copy.deepcopy(reference if reference is not None else model.actor)
    for prm in ref.parameters():
        prm.requires_grad_(False)
    pi = _layers(ref.latent_pi)
    if pi is None:
        raise ValueError("anchor_actor: the reference actor must be a Linear/ReLU MLP")
    lin = [(m.weight.detach().numpy().copy(), m.bias.detach().numpy().copy()) for k, m in pi if k == "linear"]
    model._anchor = {"weight": weight, "np_pi": lin,
                     "np_mu": (ref.mu.weight.detach().numpy().copy(), ref.mu.bias.detach().numpy().copy())}


def _anchor_action(anchor: dict, obs: np.ndarray) -> np.ndarray:
    """tanh(mu_ref(obs)) of `anchor_actor`'s frozen reference (numpy)."""
    h = obs
    for w, b in anchor["np_pi"]:
        h = np.maximum(h @ w.T + b, np.float32(0))
    return np.tanh(h @ anchor["np_mu"][0].T + anchor["np_mu"][1])


_BLAS_LIMITED = False


def _one_blas_thread() -> None:
    """Limit numpy's BLAS (OpenBLAS) to one thread, once per process (`threadpoolctl`). Its threads make
    the small matmuls of the update ~10x slower on a shared 2-core machine (a [64, 64] critic: 40 ms
    instead of 3.4 ms a gradient step); the counterpart of `torch.set_num_threads(1)`."""
    global _BLAS_LIMITED
    if not _BLAS_LIMITED:
        from threadpoolctl import threadpool_limits

        threadpool_limits(limits=1, user_api="blas")
        _BLAS_LIMITED = True


class FastSAC(SAC):
    """SB3 SAC with a lean `train()` (module doc). Construct and use exactly like `SAC`."""

    def _setup_model(self) -> None:
        super()._setup_model()
        self._lean = None
        self._anchor = None          # anchor_actor: actor regulariser toward a reference actor
        _one_blas_thread()

    def _lean_parts(self):
        """Layer lists and parameter lists, built once (and rebuilt after a load replaced the modules)."""
        key = (id(self.actor), id(self.critic), id(self.critic_target))
        if self._lean is not None and self._lean["key"] == key:
            return self._lean
        a, c, ct = self.actor, self.critic, self.critic_target
        ok = (not self.use_sde and isinstance(self.replay_buffer, ReplayBuffer)
              and type(self.replay_buffer) in (ReplayBuffer, NStepReplayBuffer)
              and not self.replay_buffer.optimize_memory_usage
              and isinstance(a.features_extractor, (FlattenExtractor, LeadingObservations))
              and isinstance(c.features_extractor, FlattenExtractor)
              and isinstance(ct.features_extractor, FlattenExtractor)
              and len(self.batch_norm_stats) == 0 and self._vec_normalize_env is None)
        parts = {"key": key, "ok": False, "numpy": False}
        if ok:
            pi = _layers(a.latent_pi)
            qs = [_layers(q) for q in c.q_networks]
            qts = [_layers(q) for q in ct.q_networks]
            if pi is not None and all(q is not None for q in qs + qts):
                n_act = a.features_extractor.n if isinstance(a.features_extractor, LeadingObservations) else None
                parts.update(ok=True, pi=pi, actor_obs=n_act, mu=[("linear", a.mu)], log_std=[("linear", a.log_std)], q=qs, qt=qts,
                             actor_params=list(a.parameters()), critic_params=list(c.parameters()),
                             target_params=list(ct.parameters()))
                def lin(layers):
                    return [(m.weight.detach().numpy(), m.bias.detach().numpy()) for kind, m in layers if kind == "linear"]

                def mlp_ok(layers, last_relu):   # Linear, ReLU, Linear, ReLU, ... (Linear last, or ReLU last for latent_pi)
                    kinds = [k for k, _ in layers]
                    n = len(kinds) // 2 if last_relu else (len(kinds) + 1) // 2
                    want = ["linear", "relu"] * n if last_relu else (["linear", "relu"] * n)[:-1]
                    return kinds == want and all(m.bias is not None for k, m in layers if k == "linear")

                numpy_ok = (mlp_ok(pi, True) and all(mlp_ok(q, False) for q in qs + qts)
                            and all(t.dtype == th.float32 for t in parts["actor_params"] + parts["critic_params"]))
                parts["numpy"] = numpy_ok
                if numpy_ok:
                    parts.update(np_actor={"pi": lin(pi), "mu": lin([("linear", a.mu)])[0],
                                           "log_std": lin([("linear", a.log_std)])[0]},
                                 np_critic=[lin(q) for q in qs], np_target=[lin(q) for q in qts])
                for opt in (a.optimizer, c.optimizer, self.ent_coef_optimizer):
                    if opt is not None:
                        try:
                            _lean_optimizer(opt)
                        except (RuntimeError, ValueError):
                            for g in opt.param_groups:
                                g["fused"], g["foreach"] = None, True
        self._lean = parts
        return parts

    def _sample_action(self, learning_starts: int, action_noise=None, n_envs: int = 1):
        """SB3's `_sample_action` with the stochastic actor run in numpy (the same torch noise draw) instead
        of `policy.predict` (action noise added as SB3 adds it); random actions before `learning_starts` and
        anything unusual go to SB3's."""
        p = self._lean_parts()
        if (not p["ok"] or not p["numpy"] or self.num_timesteps < learning_starts
                or not isinstance(self._last_obs, np.ndarray) or self._last_obs.ndim != 2):
            return super()._sample_action(learning_starts, action_noise, n_envs)
        obs = self._last_obs.astype(np.float32, copy=False)
        na = p["actor_obs"]
        n_act = int(np.prod(self.action_space.shape))
        eps = th.empty((obs.shape[0], n_act)).normal_().numpy()
        a = _np_actor(p["np_actor"], obs if na is None else obs[:, :na], eps)["a"]
        unscaled = self.policy.unscale_action(a.reshape((-1, *self.action_space.shape)))
        scaled = self.policy.scale_action(unscaled)
        if action_noise is not None:                      # as SB3: added in [-1, 1] space, clipped
            scaled = np.clip(scaled + action_noise(), -1, 1)
        return self.policy.unscale_action(scaled), scaled

    def _sample_all(self, gradient_steps: int, batch_size: int):
        """The replay batches of `gradient_steps` calls of `ReplayBuffer.sample`, as stacked tensors
        (G, B, ...): the same np.random draws in the same order (indices, then the env index per call)."""
        rb = self.replay_buffer
        if isinstance(rb, NStepReplayBuffer):        # n-step returns: SB3's own sampler, once per batch
            batches = [rb.sample(batch_size) for _ in range(gradient_steps)]
            return tuple(th.stack([getattr(b, k) for b in batches]) for k in
                         ("observations", "actions", "next_observations", "dones", "rewards", "discounts"))
        upper = rb.buffer_size if rb.full else rb.pos
        inds, envs = [], []
        for _ in range(gradient_steps):
            inds.append(np.random.randint(0, upper, size=batch_size))
            envs.append(np.random.randint(0, high=rb.n_envs, size=(batch_size,)))
        bi, ei = np.concatenate(inds), np.concatenate(envs)
        obs = rb.observations[bi, ei, :]
        nxt = rb.next_observations[bi, ei, :]
        act = rb.actions[bi, ei, :]
        done = (rb.dones[bi, ei] * (1 - rb.timeouts[bi, ei])).reshape(-1, 1)
        rew = rb.rewards[bi, ei].reshape(-1, 1)

        def t(x):
            x = th.as_tensor(np.ascontiguousarray(x), device=self.device)
            return x.reshape(gradient_steps, batch_size, *x.shape[1:])
        return t(obs).float(), t(act), t(nxt).float(), t(done), t(rew), None

    def _pi(self, p, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """(tanh-squashed sampled action, its log-probability (B, 1)) as SB3's actor.action_log_prob."""
        if p["actor_obs"] is not None:
            obs = obs[:, :p["actor_obs"]]
        latent = _forward(obs, p["pi"])
        mean = _forward(latent, p["mu"])
        log_std = th.clamp(_forward(latent, p["log_std"]), _LOG_STD_MIN, _LOG_STD_MAX)
        std = th.ones_like(mean) * log_std.exp()
        eps = th.empty(mean.shape, dtype=mean.dtype, device=mean.device).normal_()
        x = mean + eps * std
        a = th.tanh(x)
        logp = (-((x - mean) ** 2) / (2 * std ** 2) - std.log() - _LOG_SQRT_2PI).sum(dim=1)
        logp = logp - th.sum(th.log(1 - a ** 2 + _SQUASH_EPS), dim=1)
        return a, logp.reshape(-1, 1)

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        p = self._lean_parts()
        if not p["ok"]:
            if getattr(self, "_anchor", None) is not None:
                raise RuntimeError("anchor_actor needs FastSAC's lean update (Linear/ReLU nets, no gSDE)")
            return super().train(gradient_steps, batch_size)
        if p["numpy"]:
            return self._train_numpy(p, gradient_steps, batch_size)
        return self._train_torch(p, gradient_steps, batch_size)

    def _train_torch(self, p, gradient_steps: int, batch_size: int) -> None:
        """The lean update in torch autograd (any Linear/ReLU nets)."""
        self.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers += [self.ent_coef_optimizer]
        self._update_learning_rate(optimizers)
        obs_all, act_all, nxt_all, done_all, rew_all, disc_all = self._sample_all(gradient_steps, batch_size)
        auto_alpha = self.ent_coef_optimizer is not None and self.log_ent_coef is not None
        ent_losses, ents, actor_losses, critic_losses = [], [], [], []
        a_params, c_params, t_params = p["actor_params"], p["critic_params"], p["target_params"]
        gamma, tau = self.gamma, self.tau
        for step in range(gradient_steps):
            obs, actions, nxt, dones, rewards = obs_all[step], act_all[step], nxt_all[step], done_all[step], rew_all[step]
            actions_pi, log_prob = self._pi(p, obs)
            if auto_alpha:
                ent_coef = th.exp(self.log_ent_coef.detach())
                g = (log_prob.detach() + self.target_entropy).mean()
                ent_losses.append(-(self.log_ent_coef.detach() * g))
                self.log_ent_coef.grad = -g.reshape(1).to(self.log_ent_coef.dtype)
                self.ent_coef_optimizer.step()
            else:
                ent_coef = self.ent_coef_tensor
            ents.append(ent_coef.detach())
            with th.no_grad():
                next_actions, next_log_prob = self._pi(p, nxt)
                qin = th.cat([nxt, next_actions], dim=1)
                next_q = th.cat([_forward(qin, q) for q in p["qt"]], dim=1)
                next_q, _ = th.min(next_q, dim=1, keepdim=True)
                next_q = next_q - ent_coef * next_log_prob.reshape(-1, 1)
                target_q = rewards + (1 - dones) * (gamma if disc_all is None else disc_all[step]) * next_q
            qin = th.cat([obs, actions], dim=1)
            critic_loss = 0.5 * sum(F.mse_loss(_forward(qin, q), target_q) for q in p["q"])
            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()
            critic_losses.append(critic_loss.detach())
            qin = th.cat([obs, actions_pi], dim=1)
            q_pi = th.cat([_forward(qin, q) for q in p["q"]], dim=1)
            min_q, _ = th.min(q_pi, dim=1, keepdim=True)
            actor_loss = (ent_coef * log_prob - min_q).mean()
            anchor = getattr(self, "_anchor", None)
            if anchor is not None:
                o = obs if p["actor_obs"] is None else obs[:, :p["actor_obs"]]
                a_det = th.tanh(_forward(_forward(o, p["pi"]), p["mu"]))
                a_ref = th.as_tensor(_anchor_action(anchor, o.detach().numpy()))
                actor_loss = actor_loss + anchor["weight"] * ((a_det - a_ref) ** 2).sum(dim=1).mean()
            trainable = [q for q in a_params if q.requires_grad]
            grads = th.autograd.grad(actor_loss, trainable)
            for prm, gr in zip(trainable, grads):
                prm.grad = gr
            self.actor.optimizer.step()
            actor_losses.append(actor_loss.detach())
            if step % self.target_update_interval == 0:
                with th.no_grad():
                    th._foreach_mul_(t_params, 1 - tau)
                    th._foreach_add_(t_params, c_params, alpha=tau)
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/ent_coef", float(th.stack(ents).mean()))
        self.logger.record("train/actor_loss", float(th.stack(actor_losses).mean()))
        self.logger.record("train/critic_loss", float(th.stack(critic_losses).mean()))
        if ent_losses:
            self.logger.record("train/ent_coef_loss", float(th.stack(ent_losses).mean()))

    def _train_numpy(self, p, gradient_steps: int, batch_size: int) -> None:
        """The same update with the forward and backward passes written out in numpy (float32) for
        Linear-ReLU-...-Linear nets: torch's per-op overhead (~7 us an op on this VM) is most of the cost
        of a [16, 16] update; numpy's is a few us. Gradients go into the torch parameters' .grad, the
        fused Adam steps them; the torch RNG gives the Gaussian noise (the same draws as SB3's)."""
        self.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers += [self.ent_coef_optimizer]
        self._update_learning_rate(optimizers)
        obs_all, act_all, nxt_all, done_all, rew_all, disc_all = (
            None if x is None else x.numpy() for x in self._sample_all(gradient_steps, batch_size))
        n_act = act_all.shape[-1]
        noise = th.empty((gradient_steps, 2, batch_size, n_act)).normal_().numpy()
        auto_alpha = self.ent_coef_optimizer is not None and self.log_ent_coef is not None
        gamma, tau, B = np.float32(self.gamma), self.tau, batch_size
        na = p["actor_obs"]
        apar, cpar, tpar = p["np_actor"], p["np_critic"], p["np_target"]     # numpy views of the torch tensors
        a_t, c_t = p["actor_params"], p["critic_params"]
        ent_losses, ents, actor_losses, critic_losses = [], [], [], []
        for step in range(gradient_steps):
            obs, actions, nxt = obs_all[step], act_all[step], nxt_all[step]
            dones, rewards = done_all[step], rew_all[step]
            pi = _np_actor(apar, obs if na is None else obs[:, :na], noise[step, 0])
            log_prob = pi["logp"]
            if auto_alpha:
                la = self.log_ent_coef.detach()
                ent_coef = float(np.exp(la.numpy()[0]))
                g = np.float32(np.mean(log_prob + np.float32(self.target_entropy), dtype=np.float32))
                ent_losses.append(-float(la.numpy()[0]) * float(g))
                _adam(self.ent_coef_optimizer, [self.log_ent_coef], [th.tensor([-g], dtype=self.log_ent_coef.dtype)])
            else:
                ent_coef = float(self.ent_coef_tensor)
            ent_coef = np.float32(ent_coef)
            ents.append(ent_coef)
            nx = _np_actor(apar, nxt if na is None else nxt[:, :na], noise[step, 1])
            qin = np.concatenate([nxt, nx["a"]], axis=1)
            next_q = np.minimum.reduce([_np_mlp(q, qin)[0] for q in tpar])
            next_q = next_q - ent_coef * nx["logp"]
            target_q = rewards + (np.float32(1) - dones) * (gamma if disc_all is None else disc_all[step]) * next_q
            qin = np.concatenate([obs, actions], axis=1)
            loss, grads = np.float32(0), []
            for q in cpar:
                out, cache = _np_mlp(q, qin)
                err = out - target_q
                loss = loss + np.float32(0.5) * np.mean(err * err, dtype=np.float32)
                grads += _np_mlp_backward(q, cache, err * np.float32(1.0 / B))[0]
            _adam(self.critic.optimizer, c_t, [th.from_numpy(gr) for gr in grads])
            critic_losses.append(float(loss))
            qin = np.concatenate([obs, pi["a"]], axis=1)
            outs = [_np_mlp(q, qin) for q in cpar]
            qs = np.concatenate([o for o, _ in outs], axis=1)
            pick = np.argmin(qs, axis=1)                      # torch.min: the first minimum
            min_q = qs[np.arange(B), pick].reshape(-1, 1)
            actor_losses.append(float(np.mean(ent_coef * log_prob - min_q, dtype=np.float32)))
            g_a = np.zeros_like(pi["a"])
            for i, (q, (_o, cache)) in enumerate(zip(cpar, outs)):
                sel = (pick == i).astype(np.float32).reshape(-1, 1)
                if sel.any():
                    g_a += _np_mlp_backward(q, cache, -sel * np.float32(1.0 / B), need_params=False)[1][:, -n_act:]
            g_mean_extra = None
            anchor = getattr(self, "_anchor", None)
            if anchor is not None:               # + w * mean ||tanh(mu) - a_ref||^2 (anchor_actor)
                o = obs if na is None else obs[:, :na]
                a_det = np.tanh(pi["mean"])
                diff = a_det - _anchor_action(anchor, o).astype(np.float32)
                actor_losses[-1] += float(anchor["weight"] * np.mean(np.sum(diff * diff, axis=1)))
                g_mean_extra = (np.float32(2 * anchor["weight"] / B) * diff * (np.float32(1) - a_det * a_det)
                                ).astype(np.float32)
            ga = [(prm, th.from_numpy(gr)) for prm, gr in
                  zip(a_t, _np_actor_backward(apar, pi, g_a, ent_coef, B, g_mean_extra)) if prm.requires_grad]
            _adam(self.actor.optimizer, [x for x, _ in ga], [y for _, y in ga])
            if step % self.target_update_interval == 0:
                with th.no_grad():
                    th._foreach_mul_(p["target_params"], 1 - tau)
                    th._foreach_add_(p["target_params"], c_t, alpha=tau)
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/ent_coef", float(np.mean(ents)))
        self.logger.record("train/actor_loss", float(np.mean(actor_losses)))
        self.logger.record("train/critic_loss", float(np.mean(critic_losses)))
        if ent_losses:
            self.logger.record("train/ent_coef_loss", float(np.mean(ent_losses)))


def _np_mlp(layers: list, x: np.ndarray):
    """Forward of [(W, b), ...] with ReLU between layers; returns (output, cache of layer inputs)."""
    cache = [x]
    n = len(layers)
    for i, (w, b) in enumerate(layers):
        x = x @ w.T + b
        if i < n - 1:
            x = np.maximum(x, np.float32(0))
            cache.append(x)
    return x, cache


def _np_mlp_backward(layers: list, cache: list, g: np.ndarray, need_params: bool = True):
    """([dW, db per layer, in parameter order], d input) of an `_np_mlp` forward for output gradient g."""
    grads: list = []
    for i in range(len(layers) - 1, -1, -1):
        w, _b = layers[i]
        x = cache[i]
        if need_params:
            grads[:0] = [g.T @ x, g.sum(axis=0)]
        g = g @ w
        if i > 0:
            g = g * (x > 0)
    return grads, g


def _np_actor(par: dict, obs: np.ndarray, eps: np.ndarray) -> dict:
    """SB3's actor.action_log_prob in numpy: squashed Gaussian sample (noise `eps`) and log-probability."""
    hidden = [obs]
    for w, b in par["pi"]:                                  # latent_pi: every layer followed by ReLU
        hidden.append(np.maximum(hidden[-1] @ w.T + b, np.float32(0)))
    h = hidden[-1]
    mean = h @ par["mu"][0].T + par["mu"][1]
    raw = h @ par["log_std"][0].T + par["log_std"][1]
    log_std = np.clip(raw, _LOG_STD_MIN, _LOG_STD_MAX)
    std = np.exp(log_std)
    x = mean + eps * std
    a = th.tanh(th.from_numpy(x)).numpy()        # torch's tanh: near |a| = 1 an ulp moves log(1 - a^2) a lot
    one_m = np.float32(1) - a * a
    logp = (-((x - mean) ** 2) / (np.float32(2) * std * std) - np.log(std) - np.float32(_LOG_SQRT_2PI)).sum(axis=1)
    logp = logp - np.log(one_m + np.float32(_SQUASH_EPS)).sum(axis=1)
    return {"hidden": hidden, "mean": mean, "std": std, "eps": eps, "x": x, "a": a, "one_m": one_m,
            "clip_ok": ((raw >= _LOG_STD_MIN) & (raw <= _LOG_STD_MAX)).astype(np.float32),
            "logp": logp.reshape(-1, 1).astype(np.float32)}


def _np_actor_backward(par: dict, pi: dict, g_a: np.ndarray, alpha: np.float32, B: int,
                       g_mean_extra: np.ndarray | None = None) -> list:
    """Gradients (actor parameter order: latent_pi layers, mu, log_std) of mean(alpha * logp - minQ),
    given g_a = d(-mean minQ)/d action (before the tanh); `g_mean_extra`: a further loss term's gradient
    w.r.t. the Gaussian mean (anchor_actor)."""
    x, mean, std, a, one_m = pi["x"], pi["mean"], pi["std"], pi["a"], pi["one_m"]
    k = alpha * np.float32(1.0 / B)
    d = x - mean
    var = std * std
    # logp = -d^2 / (2 var) - log std - c - log(1 - a^2 + eps_s);  x = mean + eps * std;  a = tanh(x)
    g_x = g_a * one_m + k * (-d / var + np.float32(2) * a * one_m / (one_m + np.float32(_SQUASH_EPS)))
    g_mean = g_x + k * d / var
    if g_mean_extra is not None:
        g_mean = g_mean + g_mean_extra
    g_std = g_x * pi["eps"] + k * (d * d / (var * std) - np.float32(1) / std)
    g_ls = g_std * std * pi["clip_ok"]
    hidden = pi["hidden"]
    h = hidden[-1]
    out = [g_mean.T @ h, g_mean.sum(axis=0), g_ls.T @ h, g_ls.sum(axis=0)]
    g = g_mean @ par["mu"][0] + g_ls @ par["log_std"][0]
    layer_grads: list = []
    for i in range(len(par["pi"]) - 1, -1, -1):
        g = g * (hidden[i + 1] > 0)
        layer_grads[:0] = [g.T @ hidden[i], g.sum(axis=0)]
        if i > 0:
            g = g @ par["pi"][i][0]
    return layer_grads + out
