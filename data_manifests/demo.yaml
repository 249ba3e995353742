# The embedded default: procedural objects and HOI motions, nothing downloaded. Sized so that
# `make demo` finishes in about 8 minutes on the slower 2-core machines of our kind (100 sequences,
# one augmented target each); demo-large.yaml has 120 sequences with two targets each.
name: demo
output: ../out/demo            # relative to this file
seed: 0
objects:
  - kind: synthetic
    instances_per_category: 12  # 6 categories x 12 = 72 objects
    seed: 0
sources:
  - kind: synthetic
    num_sequences: 100
    seed: 0
# augmentation: which categories may replace which, and how many targets per source sequence
category_map:
  box: [box]
  chair: [chair, stool]
  stool: [stool, chair]
  table: [table]
  bottle: [bottle]
  mug: [mug]
targets_per_sequence: 1
split:
  by: sequence
  test_fraction: 0.2
  val_fraction: 0.0
# per-category correspondence training (lighter than the correspondence benchmark's 400 steps):
# 50 steps give the same refined correspondence error as 100 on chair, mug and table (0.0185,
# 0.0119, 0.0188 against 0.0185, 0.0123, 0.0187; benchmarks/bench_correspondence.py) in half the time
correspondence:
  steps: 50
# retargeting optimisation (pipeline.retarget.RetargetConfig); defaults elsewhere. 100 iterations
# (demo-large.yaml: 150): on 18 demo pairs the same gate outcome (16/18 accepted against 15/18),
# mean contact-distance error 2.8 mm against 2.3 mm; in the whole two-target build 160 of 200
# accepted against 162
retarget:
  iterations: 100
quality:
  max_penetration: 0.02
  max_penetration_increase: 0.005
  max_floating: 0.05
  min_ch_f1: 0.9
  max_contact_distance_error: 0.02
  max_bone_length_error: 0.001
  max_implausible_rest: 0.1       # an object set down must rest on a stable pose (centre of mass over its support)
shards:
  target_bytes: 134217728
  row_group_rows: 64
# build-level checks of the report (warn / fail); a failing fail-level check stops the commit
checks:
  acceptance_rate: {warn: 0.9, fail: 0.5}
  category_acceptance_rate: {warn: 0.75, fail: null}
  mean_penetration: {warn: 0.005, fail: 0.02}
  mean_penetration_increase: {warn: 0.002, fail: 0.01}
  mean_floating: {warn: 0.02, fail: 0.05}
  mean_ch_f1: {warn: 0.95, fail: 0.9}
  rejected_inputs: {warn: 0, fail: null}
  implausible_rest_rate: {warn: 0.02, fail: null}   # objects set down off a stable resting pose
