"""Test-time training: inputs, the trainer loop, checkpoints."""
