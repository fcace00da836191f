"""salsa_core.sim"""
