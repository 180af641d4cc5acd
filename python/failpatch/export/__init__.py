"""failpatch.export: turn a trained policy checkpoint into a failpatch policy directory
(contract 2, docs/contracts/2-policy-export.md; what the LeRobot exporter writes:
docs/export-lerobot.md).

    failpatch-export lerobot --policy PRETRAINED_DIR --out DIR [--tokenizer tokenizer.json]

- failpatch.export.manifest: the `policy.json` (version 2) this exporter writes, and its
  version-1 form for runtimes that read only version 1 (numpy only, no torch).
- failpatch.export.openpi_transformers: a private copy of the installed transformers with
  openpi's `transformers_replace` files over it (LeRobot's pi0.5 needs them).
- failpatch.export.lerobot_pi05: the exporter itself (needs torch, lerobot, onnx).
- failpatch.export.cli: the `failpatch-export` command.

Nothing here imports torch or lerobot at import time.
"""
