"""Pipeline stages: they compose scenarios, guides and (later) policies into datasets and runs."""
