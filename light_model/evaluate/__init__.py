"""Evaluation (FACTS §2): physical metrics on any dataset of our schema, the text–motion evaluator,
the distribution metrics on its embeddings, the paper's tables and the ablations' plumbing.

Modules: ``physical`` (FSR, penetration, contact ratio, frame-wise contact matching, through
:mod:`pipeline.metrics`), ``features`` (the evaluator's motion representation), ``evaluator``
(the two encoders, InfoNCE training, checkpoints), ``distribution`` (FID, R-precision, MM-Dist,
diversity, multimodality), ``table`` (samples folders against a ground truth, Table-1 layout)."""
