"""The only code that touches disk: stores, artifacts, manifests, atomic writes."""
