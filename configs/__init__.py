"""The shipped cases, one TOML file each (package data; `jaxphal.case_names()` lists them)."""

if __name__ != "jaxphal.configs":  # the checkout's configs/ is installed as jaxphal.configs
    raise ImportError(f"import jaxphal.configs, not {__name__} (one copy of every module)")
