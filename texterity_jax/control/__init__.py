"""Closed loop: the goal set (``goals``), the plants a loop can drive (``plants``), the one
sense -> estimate -> command loop over them (``loop``), and what shapes its commands: several hypotheses
(``hypotheses``), the floor contact kept (``contact``) and a roll about it before a turn (``pivot``)."""
