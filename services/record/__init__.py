"""Recorded sessions: MCAP recording (`koi record`), the reader every tool uses, recovery,
replay, reports and export."""
