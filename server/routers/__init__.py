"""HTTP and WebSocket routes (small routers; pydantic models at the edges)."""
