# Real R2R with the standard image features: the ResNet-152 (ImageNet) panorama features that R2R users download
# as ResNet-152-imagenet.tsv (R2R TSV: scanId, viewpointId, image_w, image_h, vfov, base64 float32 36 x 2048).
# Set VLNDIST_FEATURES to the file's path (vlndist downloads nothing). The object features of the data
# directory are put beside them (kind objects+tsv; kind tsv alone uses the image features only). The TSV is
# converted once into a memory-mapped array in $VLNDIST_CACHE, which every process of a node then shares.
# Otherwise r2r_tree_reinforce.yaml: a Tree-Transformer in the tree action space, BC then REINFORCE.
name: r2r_tree_resnet
data: r2r
features: {kind: objects+tsv, path: "${VLNDIST_FEATURES:-ResNet-152-imagenet.tsv}"}
train_split: train_rest
select_split: val_seen_rest
eval_splits: [val_seen_rest, dev_unseen]
env: {action_space: tree, tree_k: 5, reward: tree_ndtw, max_steps: 15}
model: tree_transformer
model_config: {hidden: 64, heads: 4, language_layers: 2, cross_layers: 2, ffn: 128, feature_dropout: 0.2,
               object_words: true}
feature_dim: 256
envs: 32
batch_episodes: 32
lr: 0.001
phases:
  - {algo: bc, updates: 1000}
  - {algo: reinforce, updates: 8000, lr: 0.0001}
eval_every: 500
eval_limit: 300
checkpoint_every: 500
time_budget_s: 3300
seed: 0
