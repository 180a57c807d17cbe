"""Probes kept for research, outside the product: no make target or study profile runs them.

``lab`` sits on top of the layers (it may use every package; none imports it).
``lab.learnability`` measures what a learner can read from the frames and from the object list.
"""
