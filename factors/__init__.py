"""Factors of the factorcal graph: pure residual functions with analytic Jacobians."""
