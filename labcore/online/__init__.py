"""Online preference learning (notebook 07): SAC, what every online learner shares, PEBBLE, online PPL and CPL, and
the student-as-teacher panel.
"""
