"""pvonav's shipped data: scenarios, service configs and Zenoh configs.

Not code: a package only so that the files travel in the wheel and are found
with :mod:`importlib.resources`, from a checkout and from an install alike
(see :mod:`shared.resources`).
"""
