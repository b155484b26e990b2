# DAgger with AVAST (the VRNN tracker, ELBO as an auxiliary loss) in the panoramic space, on the quickstart's world:
# 2,000 updates of noise-injected BC (beta0 0.8: in the panoramic space a wrong move is undone by walking back, and
# at 0.6 the paths got 26 m long), then 1,000 DAgger updates whose rollouts follow the teacher with probability
# falling from 0.5 to 0, labelled by the DAgger oracle, trained on the aggregated dataset. Measured at one
# thread beside another run: 655 s, val_unseen SR 0.452 / val_seen 0.456, the policy selected at DAgger update
# 2,750; the selection SR rose from 0.427 after BC to 0.521 during DAgger (docs/RESULTS.md).
name: synthetic_avast_dagger
data: synthetic
synthetic_seed: 0
synthetic: {train_houses: 64, val_seen_paths_per_house: 2}
train_split: train
select_split: val_seen
eval_splits: [val_seen, val_unseen]
env: {action_space: panoramic, tree_k: 5, reward: tree_ndtw, max_steps: 15}  # as measured (BC and DAgger use no reward)
model: avast
model_config: {tracker: avast, feature_dropout: 0.2}
feature_dim: 128
envs: 32
batch_episodes: 32
lr: 0.001
phases:
  - {algo: bc, updates: 2000, beta0: 0.8}
  - {algo: dagger, updates: 1000, beta0: 0.5, beta_min: 0.0}  # the teacher's share falls linearly from 0.5 to 0
eval_every: 250
eval_limit: 192
checkpoint_every: 500
time_budget_s: 780
seed: 0
