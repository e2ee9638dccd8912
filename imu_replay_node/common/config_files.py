"""The package's parameter files: where the shipped ones live, and reading ROS 2 parameter files
(``<node>: ros__parameters: {...}``) without rclpy.

``config/`` holds the ROS parameter files: ``calibration.yaml`` (``imu_replay_node``: the course
rig's sensor calibration), ``ukf.yaml`` (``ukf_orientation_node``: generic filter defaults) and
``penn_rig.yaml`` (the course rig's filter profile). The nodes get them through ``--ros-args
--params-file``; the batch tools read the very same files here.
"""
from __future__ import annotations

import re
from pathlib import Path

import yaml

from imu_replay_node.common.errors import ParameterError

#: The ROS package name (share directory, ``ros2 run`` prefix).
PACKAGE = "ukf_orientation"


def config_dir() -> Path:
    """The package's ``config/`` folder: the source tree's, else the installed share directory."""
    source = Path(__file__).resolve().parents[2] / "config"
    if (source / "ukf.yaml").is_file():
        return source
    try:
        from ament_index_python.packages import get_package_share_directory
        return Path(get_package_share_directory(PACKAGE)) / "config"
    except Exception:  # noqa: BLE001 - not installed as an ament package
        return source


#: Largest parameters file read (bytes); the shipped ones are ~2 KB.
MAX_PARAMETERS_FILE_BYTES = 1 << 20


class _NoAliasSafeLoader(yaml.SafeLoader):
    """SafeLoader that refuses YAML aliases (``*name``): a parameters file never needs them, and
    nested aliases ("billion laughs") expand to gigabytes from a few hundred bytes."""

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            mark = self.peek_event().start_mark
            raise yaml.YAMLError(f"YAML aliases ('*name') are not allowed in parameters files "
                                 f"(line {mark.line + 1}, column {mark.column + 1})")
        return super().compose_node(parent, index)

    def construct_mapping(self, node, deep=False):
        """A key twice in one mapping is an error (YAML would silently keep the last one)."""
        seen = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            if key in seen:
                mark = key_node.start_mark
                raise yaml.YAMLError(f"duplicate key '{key}' (line {mark.line + 1}, column {mark.column + 1})")
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


def read_parameters_document(path: str | Path) -> dict:
    """The top-level mapping of a ROS 2 parameters YAML file; raises :class:`ParameterError` with
    one line naming the file and the problem: missing, a directory, not a regular file (FIFO,
    device), a symlink loop, unreadable, larger than :data:`MAX_PARAMETERS_FILE_BYTES`, not UTF-8
    text, not YAML, YAML aliases, or not a mapping. Never blocks on a FIFO or device."""
    import errno
    import os
    import stat
    path = Path(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise ParameterError(f"{path}: file not found") from None
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise ParameterError(f"{path}: symlink loop (too many levels of symbolic links); expected a "
                                 f"YAML parameters file") from None
        if exc.errno == errno.ENOTDIR:
            raise ParameterError(f"{path}: a parent of the path is not a directory; expected a YAML "
                                 f"parameters file") from None
        raise ParameterError(f"{path}: cannot read ({exc.strerror})") from None
    if stat.S_ISDIR(st.st_mode):
        raise ParameterError(f"{path}: is a directory; expected a YAML parameters file")
    if not stat.S_ISREG(st.st_mode):
        kind = ("a FIFO" if stat.S_ISFIFO(st.st_mode) else "a device" if stat.S_ISCHR(st.st_mode)
                or stat.S_ISBLK(st.st_mode) else "a socket" if stat.S_ISSOCK(st.st_mode) else "special")
        raise ParameterError(f"{path}: is not a regular file ({kind}); expected a YAML parameters file")
    if st.st_size > MAX_PARAMETERS_FILE_BYTES:
        raise ParameterError(f"{path}: {st.st_size} bytes; expected a YAML parameters file of at most "
                             f"{MAX_PARAMETERS_FILE_BYTES} bytes")
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_PARAMETERS_FILE_BYTES + 1)
    except OSError as exc:
        raise ParameterError(f"{path}: cannot read ({exc.strerror})") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ParameterError(f"{path}: not UTF-8 text (byte {exc.start}); expected a YAML parameters file") from None
    if "\x00" in text:
        raise ParameterError(f"{path}: contains NUL bytes; expected a YAML parameters file (text)")
    try:
        doc = yaml.load(text, Loader=_NoAliasSafeLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as exc:
        detail = " ".join(str(exc).split())
        raise ParameterError(f"{path}: not a readable YAML parameters file ({detail})") from None
    if not isinstance(doc, dict):
        raise ParameterError(f"{path}: expected a mapping '<node>: {{ros__parameters: ...}}', "
                             f"got {type(doc).__name__}")
    return doc


#: Parameters every ROS 2 node has (rclpy declares them), not any node's own table.
ROS_OWN_PARAMETERS = ("use_sim_time", "start_type_description_service")


def is_ros_own_parameter(name: str) -> bool:
    """Whether ``name`` belongs to ROS rather than to a node's table: :data:`ROS_OWN_PARAMETERS`
    and the ``qos_overrides`` tree (``qos_overrides./topic.subscription.depth``, or nested in YAML)."""
    return name in ROS_OWN_PARAMETERS or name == "qos_overrides" or name.startswith("qos_overrides.")


def read_node_parameters(path: str | Path, node: str, namespace: str = "/") -> dict:
    """``ros__parameters`` that a ROS 2 parameters YAML file gives ``node`` in ``namespace``, as a
    node started with ``--params-file`` gets them: every section whose key matches its fully
    qualified name (the plain name, ``/name``, ``/ns/name``, ``/**``, ``/**/name``, ``/*/name``)
    merged in file order, a later key overriding an earlier one, as rcl applies them."""
    path = Path(path)
    doc = read_parameters_document(path)
    sections = [section["ros__parameters"] for key, section in doc.items()
                if isinstance(section, dict) and isinstance(section.get("ros__parameters"), dict)
                and _section_kind(str(key), node, namespace) != "other"]
    if not sections:
        raise ParameterError(f"{path}: no '{node}: ros__parameters:' section (top-level keys: {sorted(doc)})")
    merged: dict = {}
    for params in sections:
        merged.update(params)
    return merged


def _node_pattern(key: str) -> re.Pattern:
    """A parameters file's section key as rcl matches it against a node's fully qualified name: a
    leading ``/`` implied, ``/**`` any number of namespace levels (none too), ``/*`` exactly one."""
    key = key if key.startswith("/") else "/" + key
    parts = re.split(r"(/\*\*|/\*)", key.rstrip("/") or "/")
    return re.compile("".join("(?:/[^/]+)*" if p == "/**" else "/[^/]+" if p == "/*" else re.escape(p)
                              for p in parts))


def _section_kind(key: str, node: str, namespace: str = "/") -> str:
    """How a top-level key of a parameters file addresses ``node`` in ``namespace``: ``'own'`` (it
    matches the node's fully qualified name and names the node: ``node``, ``/ns/node``,
    ``/**/node``), ``'wildcard'`` (it matches every node there, such as ``/**``) or ``'other'``
    (another node's section, or this node's name in another namespace)."""
    fqn = namespace.rstrip("/") + "/" + node
    if not _node_pattern(key).fullmatch(fqn):
        return "other"
    return "own" if key.rstrip("/").rsplit("/", 1)[-1] == node else "wildcard"


def wildcard_only_keys(paths, node: str, namespace: str = "/") -> set[str]:
    """Keys that the ``/**``-style (wildcard) sections of the parameters files ``paths`` give every
    node and that no section of ``node`` itself names: what a shared file meant for other nodes.
    Files that cannot be read give nothing here (rcl reports them)."""
    wildcard: set[str] = set()
    own: set[str] = set()
    for path in paths:
        try:
            doc = read_parameters_document(path)
        except ParameterError:
            continue
        for key, section in doc.items():
            params = section.get("ros__parameters") if isinstance(section, dict) else None
            if not isinstance(params, dict):
                continue
            kind = _section_kind(str(key), node, namespace)
            if kind == "own":
                own.update(params)
            elif kind == "wildcard":
                wildcard.update(params)
    return wildcard - own
