# Real R2R: contrastive alignment pre-training (positives on the gold path, negatives at least 2 m from it), then
# the seq2seq floor's teacher and student forcing reading the joint representation; python -m
# benchmarks.alignment_tables --checkpoint RUN/phases/01-contrastive --split dev_unseen prints Tables 4-5.
name: r2r_ast_contrastive
data: r2r
train_split: train_rest
select_split: val_seen_rest
eval_splits: [val_seen_rest, dev_unseen]
env: {action_space: panoramic, reward: distance, max_steps: 15}
model: avast
model_config: {tracker: ast, hidden: 128, feature_dropout: 0.2, alignment: true}
feature_dim: 256
envs: 32
batch_episodes: 64
lr: 0.001
phases:
  - {algo: contrastive, updates: 1000}
  - {algo: bc, updates: 1500}
  - {algo: dagger, updates: 1500, beta0: 0.5, beta_min: 0.0}
eval_every: 500
eval_limit: 300
checkpoint_every: 500
time_budget_s: 0  # stopped by its update counts
seed: 0
