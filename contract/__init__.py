"""The contract between processes: the wire codec over the DBC, gain files, fault bits, node
states and the UDS identifiers and key derivation. Imports nothing above it."""

if __name__ != "dcmg.contract":
    raise ImportError(
        f"import dcmg.contract, not {__name__}: the contract/ folder is the dcmg.contract package"
    )
