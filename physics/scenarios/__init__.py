"""Scenarios shipped with dcmg-hil (``builtin:NAME``)."""
