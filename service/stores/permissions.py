"""File modes of what the service stores: the database, blobs and their folders are the
service user's alone (uploaded targets and checkpoints may be private)."""

OWNER_ONLY_FILE = 0o600
OWNER_ONLY_DIR = 0o700
