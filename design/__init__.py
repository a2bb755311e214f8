"""The offline designer: model → operating point → local LMIs → global LMI → certificate →
gain files. Pure computation: no files, clocks, sockets or printing in here."""
