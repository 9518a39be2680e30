"""Storage behind interfaces: a metadata store and a blob store, each picked by URL scheme."""
