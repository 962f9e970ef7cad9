"""crowdflow: learn, predict and simulate extremely dense crowds from video with CrowdMPM."""

__all__ = ["__version__"]


def __getattr__(name: str) -> str:
    """`__version__`, read from the installed metadata when first asked for: importlib.metadata loads the email
    package, which the console script's entry point (`crowdflow.__main__`) imports under its interrupt guard."""
    if name != "__version__":
        raise AttributeError(f"module 'crowdflow' has no attribute {name!r}")
    from importlib.metadata import PackageNotFoundError, version

    try:
        found = version("crowdflow")
    except PackageNotFoundError:  # running from a source tree that is not installed
        found = "0.0.0+unknown"
    globals()["__version__"] = found
    return found
