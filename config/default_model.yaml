# The default-model recipe: `make model` (= spherevlad train-default --config config/default_model.yaml).
# Trains SphereVLAD++ and SphereVLAD from scratch on CPU, evaluates them on held-out drives, and writes
# spherevlad_ros/models/<name>.pt (+ <name>.json). Relative paths are resolved from the repository root.
# Interrupted runs resume from runs/default_model/<name>/last.pt (delete it, or pass --restart, to start over).
seed: 0
models: [spherevlad, spherevlad++]   # SphereVLAD first: SphereVLAD++ starts from its trained weights

# The height signal (model/projection.py): each pixel of the 64 x 64 grid is the highest point of a polar cell
# (row: horizontal range over 50 m, column: azimuth), Scan Context's bins on the sphere. A maximum does not depend
# on how many points a cell holds, so it keeps its value across densities, and it fills about three times the
# pixels of the range image of one HDL-64 sweep. 4 azimuth slices per pixel and the canonical turn, as shipped.
projection: {bandwidth: 32, radius: 50.0, normalisation: official, subcolumns: 4, canonical_yaw: true, signal: height}
network: {variant: official}   # the variant trained; `export` below says what ships
submap: {spacing: 3.0, window: 20.0, radius: 50.0, voxel_size: 0.2, max_scans: 40}

data:
  # Simulated drives of the harder world (docs/simulation.md): 40 drives of 300 m, the five presets against the
  # four sensors in turn, same- and reverse-direction revisits, about 2,600 submaps. scan_spacing 2 m keeps every
  # 2nd metre's sweep (10 sweeps per 20 m submap), halving the rendering time.
  sim:
    - {preset: urban, sensor: hdl64, seed: 31, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: suburban, sensor: vlp16, seed: 32, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: campus, sensor: os1_64, seed: 33, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: highway, sensor: os1_128, seed: 34, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: village, sensor: hdl64, seed: 35, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: urban, sensor: os1_64, seed: 36, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: suburban, sensor: vlp16, seed: 37, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: campus, sensor: os1_128, seed: 38, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: highway, sensor: hdl64, seed: 39, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: village, sensor: vlp16, seed: 40, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: urban, sensor: os1_64, seed: 41, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: suburban, sensor: os1_128, seed: 42, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: campus, sensor: hdl64, seed: 43, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: highway, sensor: os1_64, seed: 44, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: village, sensor: vlp16, seed: 45, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: urban, sensor: os1_128, seed: 46, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: suburban, sensor: hdl64, seed: 47, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: campus, sensor: vlp16, seed: 48, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: highway, sensor: os1_64, seed: 49, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: village, sensor: os1_128, seed: 50, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: urban, sensor: hdl64, seed: 51, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: suburban, sensor: os1_64, seed: 52, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: campus, sensor: vlp16, seed: 53, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: highway, sensor: os1_128, seed: 54, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: village, sensor: hdl64, seed: 55, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: urban, sensor: vlp16, seed: 56, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: suburban, sensor: os1_64, seed: 57, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: campus, sensor: os1_128, seed: 58, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: highway, sensor: hdl64, seed: 59, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: village, sensor: os1_64, seed: 60, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: urban, sensor: vlp16, seed: 61, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: suburban, sensor: os1_128, seed: 62, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: campus, sensor: hdl64, seed: 63, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: highway, sensor: vlp16, seed: 64, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: village, sensor: os1_64, seed: 65, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: urban, sensor: os1_128, seed: 66, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: suburban, sensor: hdl64, seed: 67, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: campus, sensor: os1_64, seed: 68, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: highway, sensor: vlp16, seed: 69, length: 300, revisit: both, scan_spacing: 2.0}
    - {preset: village, sensor: os1_128, seed: 70, length: 300, revisit: both, scan_spacing: 2.0}
  # Real KITTI scans (skipped with a warning when ../shared is absent): sequences 00-02 for training; 03-05
  # stay held out for the evaluation. Each sequence gives its accumulated submaps plus every single scan;
  # a place seen once gets its positives from yaw / translation augmentation of itself.
  kitti: {root: ../shared/data/kitti_mini/sequences, sequences: ["00", "01", "02"], scans: true}
  # Points kept per submap for re-projection (all of them at the 0.2 m submap voxel).
  reproject_max_points: 80000

tuples: {positive_radius: 8.0, negative_radius: 16.0, num_positives: 2, num_negatives: 18}
# Every re-projected member is turned to a continuous yaw, moved by up to +-3 m and built from a random 30-100 %
# of its points, re-voxelised at one of kept / kept / 0.25 / 0.4 / 0.8 m: the densities and offsets users feed.
# Half the members at first, all of them from step 1000 on (step-based, so a fresh run reproduces it).
augment: {roll: true, reproject_probability: 0.5, max_translation: 3.0, revoxel: 0.0,
          revoxel_choices: [0.0, 0.0, 0.25, 0.4, 0.8], keep_fraction: 0.3}
augment_schedule:
  - {step: 1000, reproject_probability: 1.0}

# Adam at 1e-3, halved every 1500 steps, for 5100 s. "max" (paper) loss with cached hard mining: 5 of 22
# panoramas per tuple are forwarded (spherevlad_ros/training/trainer.py); a consistency term pulls the anchor's
# descriptor towards that of a second augmented view of it.
train:
  lr: 1.0e-3
  lr_step: 1500
  lr_gamma: 0.5
  batch_tuples: 4
  epochs: 1000
  max_time_s: 5100
  reduction: max
  mining: cached
  cache_refresh: 200
  consistency_weight: 1.0
  threads: 2
  checkpoint_every: 100
  log_every: 50

# SphereVLAD++ starts from the trained SphereVLAD: the same encoder and NetVLAD weights, and an attention block at
# gamma = 0, which is the identity, so step 0 is SphereVLAD exactly. It is then fine-tuned for 4100 steps at
# 2e-4, halved every 1000, with every member re-projected from the start. Of its checkpoints at steps 1000, 1900,
# 2800 and 4100 and the previous file (round 6: SphereVLAD++ trained from scratch, its step 1000), step 4100 scored
# best on the selection sets (validation drives 301-306 and KITTI 00-02, docs/model_card.md "Round 7"), by a
# rule fixed before any result was seen.
train_per_model:
  spherevlad++: {init_from_model: spherevlad, lr: 2.0e-4, lr_step: 1000, max_steps: 4100}
augment_per_model:
  spherevlad++: {reproject_probability: 1.0, schedule: []}

# Monitor only (not used for model selection): a held-out drive checked during training.
validation:
  every: 200
  sim:
    - {preset: village, sensor: os1_128, seed: 201, length: 400, revisit: both, scan_spacing: 2.0}

# What ships (docs/model_card.md): the trained weights in the invariant variant (spherevlad_ros/model/network.py:
# NetVLAD over the 8 column-rolled copies, the same descriptor for every column roll) with the training projection,
# whose canonical turn (`canonical_yaw`) makes the descriptor the same at every yaw. Both networks also append the
# panorama's ring key (its mean height per range ring, Scan Context's ring key) and its ring spectrum (the
# magnitudes of azimuthal harmonics 1..8 of 16 coarse rings), each at equal weight (model/ring_key.py,
# docs/model_card.md "The ring key appended", "The ring spectrum appended"). None changes the weights.
export:
  variant: invariant
  projection: {subcolumns: 4, canonical_yaw: true, signal: height}
  ring_key_weight: {spherevlad++: 1.0, spherevlad: 1.0}
  ring_spectrum: {spherevlad++: {weight: 1.0, rings: 16, harmonics: 8}, spherevlad: {weight: 1.0, rings: 16, harmonics: 8}}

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
