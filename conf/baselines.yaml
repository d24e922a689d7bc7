# The baselines a user would pick instead (issue 16): stable-baselines3 SAC and PPO on the same gymnasium
# environments, unconstrained and with the unsafe set as a reward penalty, judged on the system's start grid.
# make baselines  =  python -m experiments.baselines.train [key=value ...]   (e.g. seeds=[0] systems=[pendulum])
# Not part of `make reproduce`. The budgets below are what fits ~45 min on 2 cores (two jobs, one thread each).
defaults:
  - paths: default
  - _self_

seeds: [0, 1, 2]
systems: [mountain_car, pendulum]
algorithms: [sac, ppo]
variants: [unconstrained, penalty]   # unconstrained: the env's reward; penalty: r - system.<name>.penalty per unsafe step
jobs: 2                              # worker processes, one torch thread each
progress: true                       # a progress bar per run (stderr)
save_policy: true                    # log the trained SB3 model (policy.zip) as an MLflow artifact
csv: ${paths.results}/baselines.csv  # the table `make baselines` writes (one row per run)

tracking:
  uri: null                          # null: $MLFLOW_TRACKING_URI, else the embedded store ${paths.mlflow_db}
  experiment: baselines

system:
  mountain_car:
    gym_id: MountainCarContinuous-v0 # gymnasium's own env: the safelearn system below with integrator=semi_implicit
    env: mountain_car                # conf/env/<env>.yaml: barrier h = x1 + 0.8, start box, geometry.evaluation.grid
    env_overrides: {integrator: semi_implicit}
    # An unsafe swing costs ~22 steps below x1 = -0.8 (the energy pump u = sign(v) from the grid), so weight 1
    # makes it pay ~89 - 22 = 67 against ~93 for a safe success, and still more than never reaching the goal
    # (~0): much larger and standing still beats the swing that exploration must find first (DESIGN Fact 4).
    penalty: 1.0
    eval_every: 2000                 # training steps between grid evaluations
    budget: {sac: 30000, ppo: 20000} # training steps; rl-zoo: SAC 50000, PPO 20000
  pendulum:
    gym_id: safelearn/Pendulum-v0    # the project's env, built with the constructor arguments of conf/env/pendulum.yaml
    env: pendulum
    env_overrides: {}
    # Entering the unsafe sector ends the episode (so does leaving the 135 deg cone on the other side); 200 is
    # the gap between the return ceiling eps1 * T = 1000 and the success return 800, so an episode that enters
    # the sector can never score a successful penalised return.
    penalty: 200.0
    eval_every: 1000
    budget: {sac: 8000, ppo: 50000}  # rl-zoo (Pendulum-v1): SAC 20000, PPO 100000

# rl-zoo's tuned hyperparameters (hyperparams/sac.yml, ppo.yml): MountainCarContinuous-v0, and Pendulum-v1 for the
# pendulum (the closest task rl-zoo tunes). kwargs go to the SB3 constructor; n_envs and normalize (VecNormalize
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
