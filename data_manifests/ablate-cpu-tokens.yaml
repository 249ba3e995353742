# `light-hoi ablate data_manifests/ablate-cpu-tokens.yaml`: the paper's token-separation comparison
# alone (separate body / hand / object tokens against one merged human token, both on source +
# augmented rows) with three seeds, with the dataset and evaluator recipes of ablate-cpu-claims.yaml
# (a copy of that run's dataset in this output folder is reused, item by item). Two
# configurations instead of three give each model 1,000 steps in the hour (README, "Evaluating a
# model": 57.6 min from nothing, 2026-12-25, all six models at their plateau; separate against
# merged R@3 0.497 +- 0.061 against 0.427 +- 0.103, +0.8 pooled seed sd, undecided. At 800 steps
# (2026-12-21, 46.0 min, validating every 100 steps instead of 50) five of the six were at their
# plateau, R@3 +1.4 sd).
name: ablate-cpu-tokens
output: ../out/ablate-cpu-tokens      # relative to this file
comparisons: [tokens]                 # two configurations x three seeds
dataset:                       # a dataset recipe (as demo.yaml) without name, output
  seed: 0
  objects:
    - kind: synthetic
      instances_per_category: 12
      seed: 0
  sources:
    - kind: synthetic
      num_sequences: 180
      seed: 0
  category_map: {box: [box], chair: [chair, stool], stool: [stool, chair], table: [table], bottle: [bottle], mug: [mug]}
  targets_per_sequence: 1
  # unseen objects of seen categories (4 of 12 per category) and unseen categories (stool, mug):
  # their sequences are the test rows, and no training sequence is retargeted onto them
  split:
    by: object
    held_out: [stool, mug, box_000, box_001, box_002, box_003, chair_000, chair_001, chair_002, chair_003,
               table_000, table_001, table_002, table_003, bottle_000, bottle_001, bottle_002, bottle_003]
  correspondence: {steps: 60}
  retarget: {iterations: 100}
  quality:
    max_penetration: 0.02
    max_penetration_increase: 0.005
    max_floating: 0.05
    min_ch_f1: 0.9
    max_contact_distance_error: 0.02
    max_bone_length_error: 0.001
    max_implausible_rest: 0.1
  checks:                      # a small build: report, never stop the ablation
    acceptance_rate: {warn: 0.9, fail: null}
    mean_penetration: {warn: 0.005, fail: null}
    mean_penetration_increase: {warn: 0.002, fail: null}
    mean_floating: {warn: 0.02, fail: null}
    mean_ch_f1: {warn: 0.95, fail: null}
train:
  preset: cpu                  # the tiny model with the plausible-sample recipe (README)
  steps: 1000                  # per model; the cosine decay ends there
  seeds: [0, 1, 2]             # three seeds: the spread that decides what a difference means
evaluator:
  preset: tiny
  # the evaluator is the measuring instrument: it is trained on every source row (it must know
  # the held-out categories to measure them); the generative models never see the test rows
  overrides: {split: all, steps: 1200, max_frames: 120}
sample:
  steps: 50                    # DDIM steps (of K = 500 levels)
  repeats: 2                   # samples per test row: the repeats of the ± and multimodality
  guidance: paper              # m1 = {body, hand}, m2 = {object}, ω1 0.5, ω2 3, δ 250
eval:
  rprecision_batch: 32
