# Safety-constrained one-step actor-critic (thesis Algorithm 1 with the surrogate (3.13), section 4.3), with the
# thesis's learning rates; its Lagrange multiplier is its own (fixed lam, or dual ascent on the violation rate).
defaults:
  - policy: rbf
  - _self_
_target_: safelearn.agents.optimizers.actor_critic.ActorCriticOptimizer
_partial_: true
lam: ${lam}             # lambda of (3.13), the primary config's knob
multiplier: fixed       # fixed: lam as given | auto: dual ascent on the violation rate
multiplier_lr: 1.0      # auto: lam += lr * (violation rate - budget) after each iteration
violation_budget: 0.0   # auto: allowed share of steps with c >= 0
rollouts: 32            # model rollouts per iteration (on the model, Experiment 3)
epochs: 1               # passes of updates over each iteration's model data (Experiment 3)
actor_lr: 4.0e-5        # thesis 4.3
critic_lr: 1.0e-5       # thesis 4.3
gamma: 0.99             # thesis silent: effective horizon 100 steps (see the README)
penalty: literal        # (3.13) read literally: r - lam * c; hinge: r - lam * max(c, 0)
reparameterize: false   # also differentiate the penalty through the action (pathwise)
failed_c: 100.0         # c of a pair whose verification failed (a violation, fail safe)
