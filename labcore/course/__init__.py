"""What turns the lessons into a course: Otter-graded assignments, a lesson's fallback when an answer is missing,
the comparisons the graded tests make, and the setup check each lesson opens with.
"""
