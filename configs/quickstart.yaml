# The README's main job: a Tree-Transformer on the synthetic world in the tree action space, trained by
# behaviour cloning on noise-injected demonstrations for the whole time budget (beta0 0.6: two in five of the
# teacher's moves replaced by a random other move, every step labelled by the teacher, so the policy is shown how
# to get back; DART). Evaluation, selection and the saved policy use an average of the weights (weight_average
# 0.998), which allows lr 2e-3 (val_unseen 0.517 / 0.517 for seeds 0 / 1 against 0.481 / 0.477 at lr 1e-3 without
# the average, measured side by side; docs/RESULTS.md). The world has 64 training houses (the default world's 16
# are too few for the policy to generalise), and a viewpoint sees into the next room through a doorway of its room
# along a line of sight, up to 12 m (doorway_sight_m; docs/SYNTHETIC_WORLD.md): without it an exit is invisible
# from more than 2.5 m away and the policy guessed exits it could not see (val_unseen 0.608 with 12 m against
# 0.552 without). The held-out splits have R2R's sizes, 11 val_unseen and 18 test houses: a house's SR varies by
# about 0.09 for one policy, so a mean over few houses measures little (docs/RESULTS.md, "Four houses were too
# few to measure"). Object features share the instruction words' embeddings.
name: quickstart
data: synthetic
synthetic_seed: 0
synthetic: {train_houses: 64, val_seen_paths_per_house: 2, doorway_sight_m: 12.0, val_unseen_houses: 11,
            test_houses: 18}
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
lr: 0.002
weight_average: 0.998
phases:
  - {algo: bc, updates: 10000, beta0: 0.6}  # the 750 s budget ends it (about 2,200 updates on 2 idle cores)
eval_every: 400
eval_limit: 192
checkpoint_every: 500
time_budget_s: 750  # the train command takes about 13 minutes with the world and the final table (1,704 episodes)
seed: 0
