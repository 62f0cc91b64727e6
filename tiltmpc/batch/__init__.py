"""Batch solves of a problem library, the result table, comparison between methods, the worker pool."""
