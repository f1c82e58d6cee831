"""The sweep runner: studies as grids of resumable, hashed cells, in this process or on a Ray cluster, and a
seconds-long study to try a cluster.
"""
