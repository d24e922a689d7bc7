# Inverted pendulum (thesis 4.4-4.6); theta = 0 hangs down (thesis convention), theta_ref = pi is upright.
_target_: safelearn.envs.pendulum.PendulumEnv
gravity: 10.0
mass: 1.0
length: 1.0
u_max: 7.5
dt: 0.05                # thesis silent; Gym's Pendulum-v1 step
theta_unsafe: 0.7853981633974483   # 45 deg
delta_theta: 0.39269908169872414   # 22.5 deg: unsafe sector [22.5, 67.5] deg, barrier (4.5)
eps1: 5.0
eps2: 1.0               # reward 5 exp(-(theta - theta_ref)^2) (4.6)
theta_ref: 3.141592653589793
cone: 2.356194490192345 # terminate when |theta - theta_ref| > 135 deg (thesis 4.3 "cone about the reference")
terminate_unsafe: true
k_alpha: [4.0, 4.0]     # s^2 + 4 s + 4 = (s + 2)^2: poles at -2 /s (10 steps)
integrator: euler
start_theta: [2.841592653589793, 3.441592653589793]
start_omega: [-0.3, 0.3]
geometry:               # where the experiments act on this system; read by the task configs, never a constructor argument
  pairs:                # verification set around the unsafe sector [22.5, 67.5] deg
    start_low: [0.2, -1.5]
    start_high: [2.0, 1.5]
    policy_low: [-7.5]
    policy_high: [7.5]
    segment: 15
    hold: 3
    safe_starts: true           # only pairs from safe states, as in the thesis (a pair leaving the sector is not "safe exploration")
  seed_data:
    size: 80                    # transitions (Experiments 2-3)
    low: [1.6, -0.5]
    high: [3.6, 0.5]
  explore:              # exploration (re)starts between 149 and 195 deg
    horizon: 100                # proposals per exploration phase (Experiments 2-3)
    low: [2.6, -0.3]
    high: [3.4, 0.3]
  features:             # theta inside the 135 deg cone about upright, |omega| <= 8 rad/s
    low: [0.7853981633974483, -8.0]
    high: [5.497787143782138, 8.0]
  evaluation:           # the policy's mean action is evaluated on the true system from an even grid of the start box
    grid: [15, 7]               # 105 starts: theta = pi +- 0.3 (15 values), omega = +-0.3 (7 values)
    success_return: 800         # no goal state: success = every start returns 80 % of the ceiling eps1 * T = 1000
  policy_search:        # optimizer=cma: what a search on this system needs
    starts: 16                  # training starts per candidate, drawn from the start distribution
    horizon: null               # the whole 200-step episode
    margin: 0.2                 # constraint=state: h >= 0.2 at every step
    progress:                   # none: the reward is dense
      index: null
      weight: 0.0
    warm_every: 50              # search on iterations 1 and 51 of 100 (1 min of CPU per seed at most)
    patience: null              # no restarts: the dense reward ranks every candidate
  policy:               # the policy class of a policy search (optimizer=cma, optimizer/policy=system): the thesis's actor
    _target_: safelearn.agents.policy.rbf_policy
    _partial_: true
    low: ${..features.low}
    high: ${..features.high}
    samples: 1000               # "1000 samples were randomly collected from the environment" (4.3)
    n_features: 400
    gammas: [5.0, 2.0, 1.0, 0.5]
    min_std: 1.0e-5             # Table 4.1: softplus + 1e-5
  trajectory:           # thesis figure 4.16
    index: 0
    label: θ [rad] (π = upright)
    goal: null
    range: [0.2, 3.6]
