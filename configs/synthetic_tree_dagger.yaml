# DAgger with the Tree-Transformer in the tree action space, on the quickstart's world and model: 800 updates of
# noise-injected BC (beta0 0.6, as the quickstart), then 400 DAgger updates whose rollouts follow the teacher with
# probability falling from 0.5 to 0, every visited state labelled by the DAgger oracle, trained on the aggregated
# dataset. Measured at one thread beside another run: 722 s, val_unseen SR 0.438 / val_seen 0.464, the policy
# selected at the last DAgger update; the selection SR rose from 0.385 after BC to 0.484 during DAgger
# (docs/RESULTS.md).
name: synthetic_tree_dagger
data: synthetic
synthetic_seed: 0
synthetic: {train_houses: 64, val_seen_paths_per_house: 2}
train_split: train
select_split: val_seen
eval_splits: [val_seen, val_unseen]
env: {action_space: tree, tree_k: 5, reward: tree_ndtw, max_steps: 15}
model: tree_transformer
model_config: {hidden: 64, heads: 4, language_layers: 1, cross_layers: 2, ffn: 128, feature_dropout: 0.2,
               object_words: true}
feature_dim: 128
envs: 32
batch_episodes: 32
lr: 0.001
phases:
  - {algo: bc, updates: 800, beta0: 0.6}
  - {algo: dagger, updates: 400, beta0: 0.5, beta_min: 0.0}  # the teacher's share falls linearly from 0.5 to 0
eval_every: 200
eval_limit: 192
checkpoint_every: 500
time_budget_s: 780
seed: 0
