# Real R2R: AVAST (variational state tracker, ELBO auxiliary loss) in the panoramic action space on the
# REVERIE object features: behaviour cloning with the teacher (Algorithm 1's pre-training), then REINFORCE.
# Splits as configs/r2r_tree_reinforce.yaml. Sized for 60 minutes on 2 CPU cores.
name: r2r_avast_reinforce
data: r2r
train_split: train_rest
select_split: val_seen_rest
eval_splits: [val_seen_rest, dev_unseen]
env: {action_space: panoramic, candidate_order: avast, reward: ndtw, max_steps: 15}
model: avast
model_config: {tracker: avast, hidden: 128, feature_dropout: 0.2}
feature_dim: 256
envs: 32
batch_episodes: 64
lr: 0.001
phases:
  - {algo: bc, updates: 3000}
  - {algo: reinforce, updates: 800}
eval_every: 500
eval_limit: 300
checkpoint_every: 500
time_budget_s: 3300
seed: 0
