"""The store's two exceptions (their own module so the codec, the engine and the store share
them without importing each other)."""


class StoreError(RuntimeError):
    """The store refused an operation (bad input, unknown id, corrupt or foreign database)."""


class SchemaVersionError(StoreError):
    """The database was written by a different schema version than this code understands."""
