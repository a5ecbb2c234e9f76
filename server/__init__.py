"""The live system: FastAPI server, study protocol runner, episode store, workers, CLI."""
