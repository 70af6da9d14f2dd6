"""Evaluation metrics: `functional` (pure torch, the official definitions) and `modules`
(torchmetrics classes and `build_metrics`). Nothing is imported here, so that
`mfp.metrics.functional` stays importable with torch alone."""
