# The default-model recipe: `make model` (= spherevlad train-default --config config/default_model.yaml).
# Trains SphereVLAD++ and SphereVLAD from scratch on CPU, evaluates them on held-out drives, and writes
# spherevlad_ros/models/<name>.pt (+ <name>.json). Relative paths are resolved from the repository root.
# Interrupted runs resume from runs/default_model/<name>/last.pt (delete it, or pass --restart, to start over).
seed: 0
models: [spherevlad++, spherevlad]

projection: {bandwidth: 32, radius: 50.0, normalisation: official, subcolumns: 1}   # the official projection
network: {variant: official}   # the variant trained; `export` below says what ships
submap: {spacing: 3.0, window: 20.0, radius: 50.0, voxel_size: 0.4, max_scans: 40}

data:
  # Simulated drives: three town presets x four sensors, same- and reverse-direction revisits.
  # scan_spacing 2 m keeps every 2nd metre's sweep: 10 sweeps per 20 m submap, halving the rendering time;
  # a 64 x 64 panorama (5.6 deg pixels) of the voxelised submap hardly changes with denser sweeps.
  sim:
    - {preset: urban, sensor: hdl64, seed: 1, length: 500, revisit: both, scan_spacing: 2.0}
    - {preset: suburban, sensor: vlp16, seed: 2, length: 500, revisit: both, scan_spacing: 2.0}
    - {preset: campus, sensor: os1_64, seed: 3, length: 500, revisit: both, scan_spacing: 2.0}
    - {preset: urban, sensor: os1_128, seed: 4, length: 500, revisit: both, scan_spacing: 2.0}
    - {preset: suburban, sensor: hdl64, seed: 5, length: 500, revisit: both, scan_spacing: 2.0}
    - {preset: campus, sensor: vlp16, seed: 6, length: 500, revisit: both, scan_spacing: 2.0}
  # Real KITTI scans (skipped with a warning when ../shared is absent): sequences 00-02 for training; 03-05
  # stay held out for the evaluation. Each sequence gives its accumulated submaps plus every single scan;
  # a place seen once gets its positives from yaw / translation augmentation of itself.
  kitti: {root: ../shared/data/kitti_mini/sequences, sequences: ["00", "01", "02"], scans: true}
  # Points kept per submap for re-projection. 40000 (all of them here: 10-25k per submap) since the SphereVLAD++
  # fine-tuning; the main stages of the shipped models ran with 20000, which subsampled a few of the largest.
  reproject_max_points: 40000

tuples: {positive_radius: 8.0, negative_radius: 16.0, num_positives: 2, num_negatives: 18}
augment: {roll: true, reproject_probability: 0.15, max_translation: 1.0}
# From step 700 on: re-project half of the tuple members, from origins moved by up to +-3 m (translation is the
# harder perturbation; see docs/model_card.md). Step-based, so a fresh run reproduces it.
augment_schedule:
  - {step: 700, reproject_probability: 0.5, max_translation: 3.0}

# Adam at 1e-3 (the paper: 1e-4, for days on a GPU): chosen for this CPU budget (about an hour per model);
# a 5-minute trial at 1e-3 lifted the monitor drive's revisit Recall@1 from 0.79 to 0.97 within 250 tuples.
# StepLR halves it every 300 steps. "max" (paper) loss with cached hard mining: 5 of 22 panoramas per
# tuple are forwarded (spherevlad_ros/training/trainer.py), 5x the tuples/s of "mean" (bench/train.py).
train:
  lr: 1.0e-3
  lr_step: 300
  lr_gamma: 0.5
  batch_tuples: 4
  epochs: 1000
  max_time_s: 4200
  reduction: max
  mining: cached
  cache_refresh: 150
  threads: 1
  checkpoint_every: 25
  log_every: 25

# Monitor only (not used for model selection): a held-out drive checked during training.
validation:
  every: 150
  sim:
    - {preset: urban, sensor: vlp16, seed: 201, length: 400, revisit: both, scan_spacing: 2.0}

# Fine-tuning of SphereVLAD++ (spherevlad_ros/training/run.py, `finetune`): after the main stage above (which
# resumes, so a finished one takes no step), a second run starts from its last checkpoint with a fresh Adam and
# learning rate, in runs/default_model/spherevlad++-finetune. Why: the network is exactly yaw invariant only at
# multiples of 45 deg (its last SO(3) grids have 8 azimuth samples); an exact one-column roll (5.6 deg) of a
# held-out panorama moved the main stage's descriptor by 0.28, half the distance to the nearest other place,
# and held-out Recall@1 fell by ~20 points at 30/60/120/150 deg. So every tuple member is re-projected at a
# continuous yaw and a translation of up to +-3 m, re-voxelised in its turned frame like the evaluation's
# queries, and a consistency term pulls the anchor's descriptor towards that of a second such view of it.
finetune:
  spherevlad++:
    checkpoint: spherevlad++-finetune
    train: {lr: 5.0e-4, lr_step: 600, lr_gamma: 0.5, max_time_s: 4200, consistency_weight: 1.0}
    augment: {roll: true, reproject_probability: 1.0, max_translation: 3.0, revoxel: 0.4}

# What ships (docs/model_card.md): the trained weights in the invariant variant (spherevlad_ros/model/network.py:
# NetVLAD over the 8 column-rolled copies, the same descriptor for every column roll) with a 4-slice azimuth
# anti-aliased projection (model/projection.py, `subcolumns`) that first turns each cloud by the phase of its
# azimuthal harmonic (`canonical_yaw`), so the descriptor is the same at every yaw. None changes the weights.
export:
  variant: invariant
  projection: {subcolumns: 4, canonical_yaw: true}

output: {dir: spherevlad_ros/models, checkpoint_dir: runs/default_model, cache_dir: cache/submaps}

# Held-out evaluation (seeds never used above), the toolkit's protocol, all descriptors side by side.
evaluation:
  cache_dir: cache/eval
  threads: 2
  sim:   # one drive per sensor, and one per preset never trained on (highway, village)
    - {preset: urban, sensor: vlp16, seed: 101, length: 400, revisit: both, scan_spacing: 2.0}
    - {preset: suburban, sensor: hdl64, seed: 102, length: 400, revisit: both, scan_spacing: 2.0}
    - {preset: campus, sensor: os1_64, seed: 103, length: 400, revisit: both, scan_spacing: 2.0}
    - {preset: urban, sensor: os1_128, seed: 104, length: 400, revisit: both, scan_spacing: 2.0}
    - {preset: highway, sensor: hdl64, seed: 105, length: 400, revisit: both, scan_spacing: 2.0}
    - {preset: village, sensor: vlp16, seed: 106, length: 400, revisit: both, scan_spacing: 2.0}
  sim_protocol: {sets: [sweep, revisits], sweep_yaws_deg: [0, 30, 60, 90, 120, 150, 180], max_queries: 40, snr_submaps: 32}
  # KITTI: the sequences held out from training, and all six; random yaw in [0, 360), translation in [-2, 2] m.
  # Each sequence gives only ~2 database submaps, so the queries are drawn 10 times (seeds 0..9) and pooled.
  kitti: {root: ../shared/data/kitti_mini/sequences, sequences: ["03", "04", "05"], all: ["00", "01", "02", "03", "04", "05"], repeats: 10}
  kitti_protocol: {sets: [perturbed], perturb_translation: 2.0, perturb_yaw_deg: 180.0, snr_submaps: 0}
