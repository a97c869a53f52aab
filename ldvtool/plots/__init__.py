"""Figures for papers: matplotlib (imported lazily, Agg backend), PNG or PDF by file extension."""
