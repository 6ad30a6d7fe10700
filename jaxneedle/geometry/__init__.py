"""Geometry: SO(3), pinhole cameras, conics, ellipse fits, circle pose."""
