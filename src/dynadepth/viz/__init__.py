"""Pictures of depth, flow and masks."""
