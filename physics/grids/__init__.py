"""Microgrid descriptions shipped with dcmg-hil (``builtin:NAME`` on the command line)."""
