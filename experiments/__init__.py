"""Experiments: the ``brachiation`` command line (:mod:`experiments.cli`), its commands and run records."""
