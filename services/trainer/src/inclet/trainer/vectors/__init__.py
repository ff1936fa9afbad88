"""Task vectors: where a run's vectors come from, how its policy reads them (standardisation, principal
components, state history), and their offline quality."""
