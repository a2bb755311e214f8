"""The virtual microgrid: plant process, launcher/supervisor, bus adapters and recording."""

if __name__ != "dcmg.runtime":
    raise ImportError(f"import dcmg.runtime, not {__name__}: the runtime/ folder is the dcmg.runtime package")
