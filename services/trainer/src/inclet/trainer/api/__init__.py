"""HTTP layer of the trainer: routes and dependencies over the run manager."""
