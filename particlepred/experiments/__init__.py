"""The paper's experiments: the ratio sweep (Fig. 6) and the corner cases (Sec. IV-B-3)."""
