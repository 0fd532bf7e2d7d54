"""Bus tools: `koi status` (who is alive) and `koi echo` (what passes)."""
