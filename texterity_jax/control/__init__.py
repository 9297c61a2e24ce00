"""Closed loop: the goal set (``goals``), the plants a loop can drive (``plants``) and the one
sense -> estimate -> command loop over them (``loop``)."""
