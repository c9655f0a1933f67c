"""The floor every role stands on: config, wire messages, keys, seeds, atomic files, the
Transport interface with its loopback and Zenoh implementations, the Role base and the process
shell. It imports nothing of the roles, the application or the lab."""
