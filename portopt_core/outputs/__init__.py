"""What a search sends out: port and trajectory files, 3D Slicer markups, the case report,
the paper's Table I, the figures and the colours they share."""
