"""One package per method family: its config, model, world model and training objective."""
