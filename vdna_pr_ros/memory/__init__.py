"""Low-level memory helpers: spilled descriptor rows, page release, heap trim (no package deps)."""
