"""Built-in configs (datasets/, models/, scenes/ of TOML files), shipped as crowdflow.configs; see crowdflow.resources."""
