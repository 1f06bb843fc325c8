"""Learning: recognised primitives -> behaviours, forward models, learning preference, candidate buffer."""
