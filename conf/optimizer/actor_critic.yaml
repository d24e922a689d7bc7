# Safety-constrained one-step actor-critic (thesis Algorithm 1 with the surrogate (3.13), section 4.3):
# features = standard scaler + union of RBF random features (Table 4.1/4.2 inputs), fitted once on states drawn
# uniformly from the system's feature box (conf/env geometry.features), then frozen.
name: actor_critic
_target_: experiments.factories.actor_critic
_partial_: true
feature_low: ${env.geometry.features.low}
feature_high: ${env.geometry.features.high}
feature_samples: 1000   # "1000 samples were randomly collected from the environment" (4.3)
n_features: 400
gammas: [5.0, 2.0, 1.0, 0.5]
actor_lr: 4.0e-5        # thesis 4.3
critic_lr: 1.0e-5       # thesis 4.3
gamma: 0.99             # thesis silent: effective horizon 100 steps (see the README)
penalty: literal        # (3.13) read literally: r - lam * c; hinge: r - lam * max(c, 0)
reparameterize: false   # also differentiate the penalty through the action (pathwise)
failed_c: 100.0         # c of a pair whose verification failed (a violation, fail safe)
