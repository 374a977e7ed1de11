"""rbf_controller: trajectory tracking by feedback linearization plus an online RBF estimator of the model error (doc/design.md lists the subpackages)."""
