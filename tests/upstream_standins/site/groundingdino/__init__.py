"""Stand-in for ``groundingdino`` (groundingdino-py) as installed without its compiled
``groundingdino._C`` extension (upstream then warns and runs deformable attention in
pure PyTorch on the CPU only)."""
