"""The experiments, each once and named after what it studies: the course report's DPO pipeline and its cells, the
policy-label study (notebook 04), the earlier return-label protocol, Robosuite Lift (notebook 05), online learners at
equal feedback (notebook 07) and the reference-policy survey.
"""
