"""The compiled parts of the package: the step path of the wire protocol
(agents/peer/_wirefast.c, on OpenSSL's SHA-256) and the MCAP logger's step payloads and Message
records (orchestrator/log/_logfast.c). Both are optional: without a C compiler, the Python
headers or OpenSSL's headers the install goes on, and agents/peer/wire.py,
orchestrator/log/mcaplog.py and orchestrator/log/mcapwrite.py use their Python paths, which give
the same bytes and verdicts. Everything else is declared in pyproject.toml."""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "bipform.agents.peer._wirefast",
            ["agents/peer/_wirefast.c"],
            libraries=["crypto"],
            extra_compile_args=["-O2", "-Wall", "-Wextra"],
            optional=True,
        ),
        Extension(
            "bipform.orchestrator.log._logfast",
            ["orchestrator/log/_logfast.c"],
            extra_compile_args=["-O2", "-Wall", "-Wextra"],
            optional=True,
        ),
    ]
)
