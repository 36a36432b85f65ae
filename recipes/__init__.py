"""Imitation-learning recipes: one readable script per training regime plus YAML configs.

Each paper experiment is one ``recipes/configs/<name>.yaml``; ``bevad train --list`` shows them.
"""
