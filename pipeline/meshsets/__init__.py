"""Mesh sets: sources (procedural, folders, manifests, Objaverse), loading and normalising meshes,
the mesh index, symmetries, and the category split."""
