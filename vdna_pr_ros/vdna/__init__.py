"""vdna subpackage."""
