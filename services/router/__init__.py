"""`koi router`: a Zenoh router from zenoh-python, so a fresh machine needs no other binary."""
