"""An example composim plug-in: an interface, a planner and a scene.

composim finds them through the entry points of this package's ``pyproject.toml``; nothing
here needs to be imported by hand.
"""
