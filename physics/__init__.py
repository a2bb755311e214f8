"""The physics: the microgrid description, its one block model and assembly, the plant, the
operating point, scenarios and the lockstep semantics. Pure computation over the contract."""

if __name__ != "dcmg.physics":
    raise ImportError(f"import dcmg.physics, not {__name__}: the physics/ folder is the dcmg.physics package")
