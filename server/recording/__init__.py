"""Session recordings (opt-in raw frames + timing) and their deterministic replay.

- format.py: the versioned append-only file format (docs/recording.md);
- recorder.py: the hooks the live session calls while recording;
- clock.py: wall vs client-driven clock (the deterministic replay mode);
- client.py: a scripted participant over a real WebSocket (replay, tests, benchmarks);
- replay.py: `orbit replay`: play a recording back through the real server path, compare.
"""
