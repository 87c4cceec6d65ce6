"""PIN training: presets, data sources, frozen-matcher feature cache, jitted step, loop, CLI (docs/training.md)."""
