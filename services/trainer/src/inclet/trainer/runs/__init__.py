"""Many runs: the run store and run folders, the Ray scheduler, and experiment grids with their statistics."""
