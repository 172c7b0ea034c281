"""User tools on a finished dataset: ``verify``, ``stats``, ``preview``."""
