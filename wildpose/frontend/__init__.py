"""Frontend contracts (update operator, motion masker, depth prior) and their weight-free implementations."""
