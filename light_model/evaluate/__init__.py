"""Evaluation (FACTS §2): physical metrics on any dataset of our schema, the text–motion evaluator,
the distribution metrics on its embeddings, the paper's tables and the ablations' plumbing.

Modules: ``physical`` (FSR, penetration, contact ratio, frame-wise contact matching, through
:mod:`pipeline.metrics`), ``features`` (the evaluator's motion representation), ``motions`` (a
dataset's motions read for evaluation, streamed), ``evaluator`` (the two encoders, InfoNCE
training, checkpoints), ``distribution`` (FID, R-precision, MM-Dist, diversity, multimodality),
``table`` (samples folders against a ground truth, Table-1 layout), ``ablate`` (the ablation
recipe, the models and sample sets it needs, its tables and verdicts)."""
