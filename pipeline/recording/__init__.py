"""Recordings of every tick (MCAP) and their bit-exact replay."""
