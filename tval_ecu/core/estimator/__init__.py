"""The estimator: a regularized particle filter over vehicle states and tyre parameters.

``model`` is the 3-DOF longitudinal prediction model, ``smc`` the particle-filter
building blocks (weights, resampling, regularization, the Metropolis-Hastings move) and
``filter`` the filter step that the ECU runs each cycle.
"""
