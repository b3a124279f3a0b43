"""The controllers: the adaptive kinematic law (:mod:`.kinematic`), the dynamic laws and their
registry (:mod:`.smc`) and the compiled controller step (:mod:`.controller`).

The public names are exported from ``smctrack`` itself.
"""
