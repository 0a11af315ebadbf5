"""Builds linesam's one native part, the Bayes-tree destructor that ``linesam.bayes_tree_patch``
loads (see there); everything else is in pyproject.toml. The build is optional: without a C++
compiler linesam installs and runs with GTSAM's own destructor."""

from setuptools import Extension, setup

setup(ext_modules=[Extension(
    "linesam._native.bayes_tree_destructor",
    ["src/linesam/_native/bayes_tree_destructor.cpp"],
    language="c++", optional=True,
    extra_compile_args=["-std=c++17", "-O2", "-fvisibility=hidden",
                        "-fvisibility-inlines-hidden"])])
