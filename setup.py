"""The one compiled part of the package: the step path of the wire protocol
(agents/_wirefast.c, on OpenSSL's SHA-256). It is optional: without a C compiler, the Python
headers or OpenSSL's headers the install goes on and agents/wire.py uses its Python path,
which gives the same bytes and verdicts. Everything else is declared in pyproject.toml."""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "bipform.agents._wirefast",
            ["agents/_wirefast.c"],
            libraries=["crypto"],
            extra_compile_args=["-O2", "-Wall", "-Wextra"],
            optional=True,
        )
    ]
)
