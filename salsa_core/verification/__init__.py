"""salsa_core.verification"""
