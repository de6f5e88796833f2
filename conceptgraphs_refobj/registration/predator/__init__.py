"""PREDATOR (Huang et al., CVPR 2021): overlap-aware learned registration.

Torch is imported only by the submodules that need it, so the rest of the
package (and FPFH-only users) work without torch installed.
"""
