"""Shared machinery every layer may use: the ``LAB_PROFILE`` switch, the machine's arithmetic, where files go and
how they are written atomically, progress bars, worker processes, memory and seed-level statistics. Imports nothing
else of labcore.
"""
