"""po4ao: PO4AO reinforcement-learning AO control over Eclipse Zenoh."""
