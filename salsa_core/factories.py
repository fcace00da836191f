"""Build the descriptor extractor and the verifier that ``PipelineConfig.descriptor`` names."""

from __future__ import annotations

from salsa_core.config import PipelineConfig


def make_extractor(config: PipelineConfig):
    """Scan Context (no weights needed) or SALSA (the shipped or configured checkpoint)."""
    if config.descriptor == "salsa":
        from salsa_core.descriptor.extractor import DescriptorExtractor

        return DescriptorExtractor(config.salsa)
    from salsa_core.descriptor.scan_context import ScanContextExtractor

    return ScanContextExtractor(config.scan_context)


def make_verifier(config: PipelineConfig):
    """ICP verification for Scan Context; SpectralGV + RANSAC + ICP for SALSA."""
    if config.descriptor == "salsa":
        from salsa_core.verification.salsa_verifier import SalsaVerifier

        return SalsaVerifier(config.spectral_gv, config.ransac, config.icp, config.icp_gates, config.salsa_gates)
    from salsa_core.verification.icp_verifier import IcpVerifier

    return IcpVerifier(config.icp, config.icp_gates)
