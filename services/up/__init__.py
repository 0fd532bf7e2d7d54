"""`koi up`: the whole loop as separate processes over Zenoh, and what it writes."""
