"""The paper's theory as pure numpy: robot constants, certificates (Theorems 1-2), sets, design."""
