"""backbones subpackage."""
