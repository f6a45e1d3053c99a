"""Offline work without a network: the world model (motion, tracks), closed-loop simulation, analysis and plots."""
