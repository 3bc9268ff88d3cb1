"""The Bayesian Occupancy Filter estimator (Fulgenzi et al. 2007; Coué et al. 2006).

``filter`` holds the pure predict / update kernels and the stateful wrapper,
``sensor_model`` the inverse sensor model that turns a laser scan into an
observed occupancy grid, ``cluster`` the object labelling of the filtered grid.
"""
