"""Planning-based prediction: the IRL cost (Laplace max-ent IRL) and the MPC optimum."""
