"""The ``pvonav`` command line: closed-loop runs, figure 4, benchmarks, the stack launcher.

The launcher is the one package that composes the services' pure cores; the
services themselves never import each other.
"""
