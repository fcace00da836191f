"""salsa_core.descriptor"""
