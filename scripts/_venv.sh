# Sourced by scripts/demo.sh and scripts/test.sh: `venv_install EXTRAS` creates .venv (with
# ${PYTHON:-python3}) if missing and installs the package into it, editable, with EXTRAS.

# pip here warns about every configured local index location it skips, and setuptools
# about every editable install (the lenient finder); hide only those two notices.
pip_quiet() {
    .venv/bin/python -W 'ignore:Editable installation' -m pip "$@" 2>&1 |
        { grep -v "^WARNING: Location '.*' is ignored" || true; }
}

venv_install() {
    if [ ! -x .venv/bin/python ]; then
        echo "==> creating .venv with ${PYTHON:-python3} ($("${PYTHON:-python3}" --version 2>&1))"
        "${PYTHON:-python3}" -m venv .venv
    fi
    echo "==> installing sandwich_estimator[$1] into .venv"
    local start=$SECONDS
    pip_quiet install -q --upgrade pip
    pip_quiet install -q -e ".[$1]"
    # the package's bytecode, as a plain `pip install .` compiles it at install time: with
    # PYTHONDONTWRITEBYTECODE=1 in the environment (as on this machine) an editable install
    # would otherwise be compiled from source by every process that imports it (≈ 80 ms per
    # `sandwich` command or node start; a stale file after an edit is simply recompiled)
    .venv/bin/python -m compileall -q sandwich_estimator
    echo "    done in $((SECONDS - start)) s"
}
