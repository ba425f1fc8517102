"""Training of DFPNet (paper section 4.1): configs, the distributed custom loop, checkpoints,
logging, CLI.

- `config`: `TrainConfig` (schedule, optimiser, guards, logging cadence) and the run configuration
  written to `RUN/config.json`;
- `strategy`: `tf.distribute` strategy selection (Mirrored, or MultiWorkerMirrored under
  `TF_CONFIG`);
- `step`: the two-pass train step under the strategy, with the non-finite guard;
- `checkpoint`: `tf.train.CheckpointManager` wrapper, automatic resume, `load_model_from_run`;
- `reporting`: metrics.jsonl, TensorBoard scalars and images, the console progress bar;
- `loop`: `train()`, the custom training loop;
- `cli`: `dfpnet-train`.
"""
