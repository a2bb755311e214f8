"""The reference simulation of the deployed controllers, the droop baseline, run metrics,
plots and the sharing-layer trade-off study."""

if __name__ != "dcmg.simulation":
    raise ImportError(
        f"import dcmg.simulation, not {__name__}: the simulation/ folder is the dcmg.simulation package"
    )
