"""Core types every stage shares (clouds, trajectories, transforms, alignment, errors); imports nothing else of mapfuse."""
