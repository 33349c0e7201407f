"""The experiment configs (TOML files), installed with the package as `vanir_torch.configs`."""
