"""Imaging policies (``[imaging] use = ...``): at each pulse opportunity of the source, fire or skip.

``fixed`` fires every opportunity (the C-arm's configured pulse rate). ``adaptive`` fires only
when the navigation state needs an image (uncertainty, an expected milestone change to confirm,
the response to a command, a suspected stall, recovery, the goal) and at a floor rate otherwise.
A policy only decides *when to look*; no command is ever derived from its predictions.
"""
