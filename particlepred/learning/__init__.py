"""Learning-based prediction: the CVAE that samples joint (pred, ego) futures (torch)."""
