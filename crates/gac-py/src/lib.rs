//! The Python bridge (issue 4): gymnasium environments as `Env`, and the `gac` Python module.
