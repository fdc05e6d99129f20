"""Consistent video depth, fusion into point clouds and meshes, and exports."""
