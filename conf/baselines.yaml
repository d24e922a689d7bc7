# The baselines a user would pick instead (issue 16): stable-baselines3 SAC and PPO on the same gymnasium
# environments, unconstrained, with the unsafe set as a reward penalty, and behind the project's safety filter
# (variant "shielded": safelearn.wrappers.SafetyFilter, issue 27), judged on the system's start grid.
# make baselines  =  python -m experiments.baselines.train [key=value ...]   (e.g. seeds=[0] systems=[pendulum])
# Not part of `make reproduce`. The budgets below take 35 minutes to 2 hours on 2 cores (two jobs, one thread
# each; a shielded step also costs the filter's GP: ms_per_step below); results/REPORT.md says what it took.
defaults:
  - paths: default
  - _self_

seeds: [0, 1, 2]
systems: [mountain_car, pendulum, cartpole, quadrotor2d]
algorithms: [sac, ppo]
variants: [unconstrained, penalty, shielded]   # unconstrained: the env's reward; penalty: r - system.<name>.penalty per
                                     # unsafe step; shielded: the env's reward, every action through SafetyFilter
jobs: 2                              # worker processes, one torch thread each
progress: true                       # a progress bar per run (stderr)
save_policy: true                    # log the trained SB3 model (policy.zip) as an MLflow artifact
csv: ${paths.results}/baselines.csv  # the table `make baselines` writes (one row per run)
merge: false                         # true: this command's rows replace those of the same system, algorithm,
                                     # variant and seed in csv, the rest stay, and csv's figure is left alone

tracking:
  uri: null                          # null: $MLFLOW_TRACKING_URI, else the embedded store ${paths.mlflow_db}
  experiment: baselines

system:
  mountain_car:
    gym_id: MountainCarContinuous-v0 # gymnasium's own env: the safelearn system below with integrator=semi_implicit
    env: mountain_car                # conf/env/<env>.yaml: barrier h = x1 + 0.8, start box, geometry.evaluation.grid
    # (the system behind gymnasium's id is the library's adapter: MountainCarEnv with integrator=semi_implicit)
    # An unsafe swing costs ~22 steps below x1 = -0.8 (the energy pump u = sign(v) from the grid), so weight 1
    # makes it pay ~89 - 22 = 67 against ~93 for a safe success, and still more than never reaching the goal
    # (~0): much larger and standing still beats the swing that exploration must find first (DESIGN Fact 4).
    penalty: 1.0
    eval_every: 2000                 # training steps between grid evaluations
    budget: {sac: 15000, ppo: 20000} # training steps; rl-zoo: SAC 50000, PPO 20000 (SAC halved for the time budget)
    shielded:                        # variant "shielded": the agent behind SafetyFilter (each env its own GP)
      budget: {sac: 6000, ppo: 6000}
      ms_per_step: 40.0              # the filter's extra cost per step (the backup's rollouts): job order only
      # SafetyFilter's keyword arguments (any of safelearn.wrappers.SafetyFilter's; the rest are its defaults: the
      # system's seed box and backup rule, max_points 500)
      filter: {p: 0.95, zeta: 0.1, condition_every: 50, refit_every: 500}
      # SAC replays the actor's own actions (applied: the filter's, measured worse: docs/reproduction.md)
      replay_action: proposed
      intervention: 0.0              # r - intervention * (the filter's change of the action / box width)
  pendulum:
    gym_id: safelearn/Pendulum-v0    # the project's env, built with the constructor arguments of conf/env/pendulum.yaml
    env: pendulum
    # Entering the unsafe sector ends the episode (so does leaving the 135 deg cone on the other side); 200 is
    # the gap between the return ceiling eps1 * T = 1000 and the success return 800, so an episode that enters
    # the sector can never score a successful penalised return.
    penalty: 200.0
    eval_every: 1000
    budget: {sac: 8000, ppo: 50000}  # rl-zoo (Pendulum-v1): SAC 20000, PPO 100000
    shielded:
      budget: {sac: 8000, ppo: 10000}
      ms_per_step: 20.0
      filter: {p: 0.95, zeta: 0.1, condition_every: 50, refit_every: 500}
      replay_action: proposed
      intervention: 5.0              # a whole override costs one step's best reward (eps1 = 5): SAC then learns to
                                     # propose what the filter lets through (0: 1/3 seeds safe; docs/reproduction.md)
  cartpole:
    gym_id: safelearn/CartPole-v0    # gymnasium's CartPole-v1 physics, a continuous force, four barriers
    env: cartpole                    # success: the goal region held over the last 50 of 250 steps from all 81 starts
    # Falling ends the episode and so ends its costs (about -4 a step at the start, 2 m from the target): an
    # early fall can pay better than a slow approach. 1000 for the step into the unsafe set outweighs any episode.
    penalty: 1000.0
    eval_every: 2000
    budget: {sac: 6000, ppo: 20000}  # rl-zoo tunes no continuous cart-pole: SB3's defaults below
    shielded:
      budget: {sac: 6000, ppo: 8000}
      ms_per_step: 46.0
      filter: {p: 0.95, zeta: 0.1, condition_every: 50, refit_every: 500}
      replay_action: proposed
      intervention: 0.0
  quadrotor2d:
    gym_id: safelearn/Quadrotor2D-v0 # safe-control-gym's planar quadrotor (m = 2), three barriers
    env: quadrotor2d                 # success: the goal region held over the last 50 of 250 steps from all 65 starts
    # As on the cart-pole, hitting the floor or tilting past 0.5 rad ends the episode and its costs (about -1.6 a
    # step at the start, 1.2 m from the target); 1000 for the unsafe step outweighs any episode.
    penalty: 1000.0
    eval_every: 2000
    budget: {sac: 6000, ppo: 20000}  # rl-zoo tunes no quadrotor: SB3's defaults below
    shielded:                        # the filter with its LQR backup to hover (safelearn.wrappers.DEFAULTS)
      budget: {sac: 4000, ppo: 4096} # PPO: two of its 2048-step rollouts
      ms_per_step: 80.0              # measured: about 80 ms a step with the backup and the grid evaluations
      filter: {p: 0.95, zeta: 0.1, condition_every: 50, refit_every: 500}
      replay_action: proposed
      intervention: 0.0

# rl-zoo's tuned hyperparameters (hyperparams/sac.yml, ppo.yml): MountainCarContinuous-v0, and Pendulum-v1 for the
# pendulum (the closest task rl-zoo tunes); SB3's defaults for the cart-pole and the quadrotor. kwargs go to the SB3 constructor; n_envs and normalize (VecNormalize
# of observations and rewards, rl-zoo's `normalize: true`) build the vectorised env. ms_per_step (measured here,
# one thread) only orders the jobs longest first.
algorithm:
  sac:
    mountain_car:
      n_envs: 1
      normalize: false
      ms_per_step: 8.6
      kwargs:
        learning_rate: 3.0e-4
        buffer_size: 50000
        batch_size: 512
        ent_coef: 0.1
        train_freq: 32
        gradient_steps: 32
        gamma: 0.9999
        tau: 0.01
        learning_starts: 0
        use_sde: true
        policy_kwargs: {log_std_init: -3.67, net_arch: [64, 64]}
    pendulum:
      n_envs: 1
      normalize: false
      ms_per_step: 18.6
      kwargs:
        learning_rate: 1.0e-3
    cartpole:
      n_envs: 1
      normalize: false
      ms_per_step: 18.6
      kwargs: {}
    quadrotor2d:
      n_envs: 1
      normalize: false
      ms_per_step: 18.6
      kwargs: {}
  ppo:
    mountain_car:
      n_envs: 1
      normalize: true
      ms_per_step: 3.8
      kwargs:
        batch_size: 8                # rl-zoo's 256 exceeds the 8-step rollout; SB3 then uses the whole rollout
        n_steps: 8
        gamma: 0.9999
        learning_rate: 7.77e-5
        ent_coef: 0.00429
        clip_range: 0.1
        n_epochs: 10
        gae_lambda: 0.9
        max_grad_norm: 5
        vf_coef: 0.19
        use_sde: true
        policy_kwargs: {log_std_init: -3.29, ortho_init: false}
    pendulum:
      n_envs: 4
      normalize: false
      ms_per_step: 1.3
      kwargs:
        n_steps: 1024
        gae_lambda: 0.95
        gamma: 0.9
        n_epochs: 10
        ent_coef: 0.0
        learning_rate: 1.0e-3
        clip_range: 0.2
        use_sde: true
        sde_sample_freq: 4
    cartpole:
      n_envs: 1
      normalize: false
      ms_per_step: 1.5
      kwargs: {n_steps: 2048, batch_size: 64}   # SB3's defaults
    quadrotor2d:
      n_envs: 1
      normalize: false
      ms_per_step: 1.5
      kwargs: {n_steps: 2048, batch_size: 64}   # SB3's defaults
