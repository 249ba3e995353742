# `light-hoi train --dataset out/demo --preset cpu --config data_manifests/train-cpu-hands-first.yaml --out runs/cpu-hands-first`:
# train-cpu-hands.yaml (the `cpu` preset, `loss.fs: 50`, fingers from their wrists) with every
# window taken from its sequence's first frame (`data.start: first`) instead of a random start: the
# samples begin the action where the data does (the object at the first frame 0.07-0.08 m, ADD-S,
# from where the test row has it, against 0.22-0.35 m with random starts; benchmarks/object_pose.py),
# but only the first 120 frames of each sequence are trained on (57% of the demo's training
# frames). Measured 2026-12-24 on the demo's 22 test rows, LIGHT guidance, 50 DDIM steps, 12
# samples a row (README, "A CPU-sized model", where a window starts): seed 1 (`seed: 1`,
# `data: {seed: 1}`): R@3 0.754, FSR 0.59x the ground truth's, penetration 1.93x, jitter 1.56x,
# bones 3.51 mm, C_F1 0.496 (0.348 with random starts), 19.5 minutes; seed 2: R@3 0.705, FSR
# 0.23x, penetration 3.56x (over the 2x asked), jitter 1.53x, bones 4.59 mm, C_F1 0.461.
# train-cpu-hands.yaml stays the recipe to use.
data: {joints: hand_local, start: first}
loss: {fs: 50.0}
