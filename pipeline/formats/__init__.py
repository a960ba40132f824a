"""Data formats users bring or take: Zero123's views_release, BOP (LINEMOD), CO3D v2, real views."""
