"""Level-parameterized environments."""
