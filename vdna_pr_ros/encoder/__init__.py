"""encoder subpackage."""
