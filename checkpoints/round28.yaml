# Round 28 (docs/model_card.md "Round 28"): SphereVLAD++ trained from random weights on round 26's data (40
# simulated drives plus one re-rendered view of every simulated submap, KITTI 00-02), with the descriptor's ring key
# and ring spectrum in training, training queries moved by up to 5 m; Adam 1e-3 halved every 3,000 steps, 15,000
# steps, one thread.
# Run from the repository root: spherevlad train --config checkpoints/round28.yaml --model spherevlad++ --output
# runs/round28/out/spherevlad++.pt
seed: 0
models:
- spherevlad++
projection:
  bandwidth: 32
  radius: 50.0
  normalisation: official
  subcolumns: 4
  canonical_yaw: true
  signal: height
network:
  variant: official
submap:
  spacing: 3.0
  window: 20.0
  radius: 50.0
  voxel_size: 0.2
  max_scans: 40
data:
  sim:
  - preset: urban
    sensor: hdl64
    seed: 31
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: suburban
    sensor: vlp16
    seed: 32
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: campus
    sensor: os1_64
    seed: 33
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: highway
    sensor: os1_128
    seed: 34
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: village
    sensor: hdl64
    seed: 35
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: urban
    sensor: os1_64
    seed: 36
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: suburban
    sensor: vlp16
    seed: 37
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: campus
    sensor: os1_128
    seed: 38
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: highway
    sensor: hdl64
    seed: 39
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: village
    sensor: vlp16
    seed: 40
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: urban
    sensor: os1_64
    seed: 41
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: suburban
    sensor: os1_128
    seed: 42
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: campus
    sensor: hdl64
    seed: 43
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: highway
    sensor: os1_64
    seed: 44
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: village
    sensor: vlp16
    seed: 45
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: urban
    sensor: os1_128
    seed: 46
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: suburban
    sensor: hdl64
    seed: 47
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: campus
    sensor: vlp16
    seed: 48
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: highway
    sensor: os1_64
    seed: 49
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: village
    sensor: os1_128
    seed: 50
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: urban
    sensor: hdl64
    seed: 51
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: suburban
    sensor: os1_64
    seed: 52
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: campus
    sensor: vlp16
    seed: 53
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: highway
    sensor: os1_128
    seed: 54
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: village
    sensor: hdl64
    seed: 55
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: urban
    sensor: vlp16
    seed: 56
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: suburban
    sensor: os1_64
    seed: 57
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: campus
    sensor: os1_128
    seed: 58
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: highway
    sensor: hdl64
    seed: 59
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: village
    sensor: os1_64
    seed: 60
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: urban
    sensor: vlp16
    seed: 61
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: suburban
    sensor: os1_128
    seed: 62
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: campus
    sensor: hdl64
    seed: 63
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: highway
    sensor: vlp16
    seed: 64
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: village
    sensor: os1_64
    seed: 65
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: urban
    sensor: os1_128
    seed: 66
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: suburban
    sensor: hdl64
    seed: 67
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: campus
    sensor: os1_64
    seed: 68
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: highway
    sensor: vlp16
    seed: 69
    length: 300
    revisit: both
    scan_spacing: 2.0
  - preset: village
    sensor: os1_128
    seed: 70
    length: 300
    revisit: both
    scan_spacing: 2.0
  kitti:
    root: ../shared/data/kitti_mini/sequences
    sequences:
    - '00'
    - '01'
    - '02'
    scans: true
  reproject_max_points: 80000
  rendered_views:
    views: 1
    max_translation: 5.0
    scans: 5
tuples:
  positive_radius: 8.0
  negative_radius: 16.0
  num_positives: 2
  num_negatives: 18
augment:
  roll: true
  reproject_probability: 0.5
  max_translation: 5.0
  revoxel: 0.0
  revoxel_choices:
  - 0.0
  - 0.0
  - 0.25
  - 0.4
  - 0.8
  keep_fraction: 0.3
augment_schedule:
- step: 1000
  reproject_probability: 1.0
train:
  lr: 0.001
  lr_step: 1500
  lr_gamma: 0.5
  batch_tuples: 4
  epochs: 1000
  max_time_s: 1000000.0
  reduction: max
  mining: cached
  cache_refresh: 200
  consistency_weight: 1.0
  threads: 1
  checkpoint_every: 100
  log_every: 50
  ordinal_weight: 1.0
  ordinal_margin: 0.05
  ordinal_gap: 2.0
  ring_key_weight: 1.0
  ring_spectrum:
    weight: 1.0
    rings: 16
    harmonics: 8
train_per_model:
  spherevlad++:
    lr: 0.001
    lr_step: 3000
    max_steps: 15000
validation:
  every: 200
  sim:
  - preset: village
    sensor: os1_128
    seed: 201
    length: 400
    revisit: both
    scan_spacing: 2.0
export:
  variant: invariant
  ring_key_weight: 1.0
  ring_spectrum:
    weight: 1.0
    rings: 16
    harmonics: 8
  projection:
    subcolumns: 4
    canonical_yaw: true
    signal: height
output:
  dir: runs/round28/out
  checkpoint_dir: runs/round28
  cache_dir: cache/submaps
