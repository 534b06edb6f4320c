"""How the services talk: the Zenoh bus (the only module importing zenoh) and its in-process fake,
the key names, the messages and their codec, and the links that pair both ends of each protocol."""
