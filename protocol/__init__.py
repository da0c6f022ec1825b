"""The wire: key expressions, typed messages, msgpack codec and the Zenoh config helper (next issue)."""
