"""docs/mqtt.md stays true to the code: the schema section, the ACL, and the shell signing recipe."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import time
from pathlib import Path

import pytest

from swarmctl.telemetry.commands import CommandVerifier
from swarmctl.telemetry.mqtt import example_acl
from swarmctl.telemetry.schemas import BEGIN_MARK, END_MARK, rewrite_doc, schemas_markdown

DOC = Path(__file__).resolve().parents[2] / "docs" / "mqtt.md"


def test_schema_section_is_generated_from_the_code() -> None:
    text = DOC.read_text()
    assert BEGIN_MARK in text and END_MARK in text
    assert schemas_markdown() in text
    assert rewrite_doc(text) == text, "run: python -m swarmctl.telemetry.schemas docs/mqtt.md"


def test_acl_in_the_doc_is_example_acl() -> None:
    assert example_acl("swarmctl") in DOC.read_text()


@pytest.mark.skipif(shutil.which("openssl") is None or shutil.which("bash") is None, reason="needs bash and openssl")
def test_shell_signing_recipe_makes_accepted_commands() -> None:
    text = DOC.read_text()
    canon = re.search(r"^canon=.*$", text, re.M)
    mac = re.search(r"^mac=.*$", text, re.M)
    pub = re.search(r'-m "(\$\{canon.*\})"$', text, re.M)
    assert canon and mac and pub, "the signing recipe moved"
    secret = "doc-test-secret-0123456789"
    script = f"{canon.group(0)}\n{mac.group(0)}\nprintf '%s' \"{pub.group(1)}\"\n"
    out = subprocess.run(["bash", "-c", script], capture_output=True, text=True, check=True, timeout=30,
                         env={**os.environ, "SWARMCTL_CMD_SECRET": secret})
    cmd = CommandVerifier(secret.encode(), "triangle").verify(out.stdout, now_s=time.time())
    assert (cmd.kind, cmd.operator) == ("hold", "alice")
