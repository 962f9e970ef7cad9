"""Built-in pipelines (NAME.toml), shipped as crowdflow.pipelines; see crowdflow.resources."""
