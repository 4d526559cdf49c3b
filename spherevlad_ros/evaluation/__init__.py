"""Place-recognition evaluation: recall metrics, the SphereVLAD++ paper's protocol, plots."""
