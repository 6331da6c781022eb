"""Renders labelled datasets from the twin, trains and evaluates the perception nets.

Kept apart from russ_sim.perception so that perception stays a function of images."""
