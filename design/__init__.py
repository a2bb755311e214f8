"""The offline designer: model → operating point → local LMIs → global LMI → certificate →
gain files. Pure computation: no files, clocks, sockets or printing in here."""

if __name__ != "dcmg.design":
    raise ImportError(f"import dcmg.design, not {__name__}: the design/ folder is the dcmg.design package")
