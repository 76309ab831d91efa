"""A random-weight diffusion policy for tests: the network of a PolicyConfig, n parameter sets
(seeds 0..n-1) and one normaliser fitted to 50 standard-normal observations and 50 actions
uniform in [-1, 1] (numpy seed 0), so that tests need no training."""
import jax
import numpy as np

from ppguide_jax.diffusion.policy import DiffusionPolicy, PolicyConfig, PolicyParams, fit_normalizer


def net_init(policy: DiffusionPolicy):
  """``key -> network parameters`` of ``policy``, compiled once. On CPU without XLA's backend
  optimisations: the init's random initialisers took 9 s of XLA:CPU compile on 2 cores (eager
  about as long), 2.8 s so; the values equal the library's ``policy.init`` to float32's last bits
  (5.96e-8 at most, measured), which no test depends on."""
  opts = {"xla_backend_optimization_level": 0} if jax.default_backend() == "cpu" else {}
  return jax.jit(policy.init).lower(jax.random.key(0)).compile(compiler_options=opts)


def tiny_config(obs_dim: int, act_dim: int, *, pred_horizon: int = 8, action_horizon: int = 4, **kw) -> PolicyConfig:
  """The tests' tiny U-Net policy: down_dims (8, 16), an 8-wide step embedding, 4 diffusion steps."""
  return PolicyConfig(obs_dim=obs_dim, act_dim=act_dim, pred_horizon=pred_horizon, action_horizon=action_horizon,
                      down_dims=(8, 16), diffusion_step_embed_dim=8, num_train_steps=4, **kw)


def random_policy(cfg: PolicyConfig, n: int = 1):
  """Returns (policy, [PolicyParams] * n): parameter set i initialised from jax.random.key(i)."""
  policy = DiffusionPolicy(cfg)
  rng = np.random.default_rng(0)
  norm = fit_normalizer(rng.normal(size=(50, cfg.obs_dim)), rng.uniform(-1, 1, size=(50, cfg.act_dim)))
  init = net_init(policy)
  return policy, [PolicyParams(net=init(jax.random.key(i)), normalizer=norm) for i in range(n)]
