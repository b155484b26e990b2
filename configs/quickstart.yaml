# The README's main job: a Tree-Transformer on the synthetic world in the tree action space, trained by
# behaviour cloning on noise-injected demonstrations (beta0 0.8: a fifth of the teacher's moves replaced by a random
# other move, every step labelled by the teacher, so the policy is shown how to get back; DART), then REINFORCE
# (tree-nDTW reward) at a tenth of the BC learning rate until the time budget. Measured (ninth session, idle 2-core
# machine): val_unseen SR 0.465 / val_seen 0.404, against 0.354 / 0.331 with plain demonstrations
# (docs/RESULTS.md). The world has 64 training houses (the default world's 16 are too few for the policy to
# generalise). Object features share the instruction words' embeddings.
name: quickstart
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
  - {algo: bc, updates: 1200, beta0: 0.8}
  - {algo: reinforce, updates: 5000, lr: 0.0001}
eval_every: 400
eval_limit: 192
checkpoint_every: 500
time_budget_s: 780
seed: 0
