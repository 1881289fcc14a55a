"""robosuite: the Panda arm, its observation layout and its scripted experts."""
