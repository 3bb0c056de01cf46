"""The package's import graph (every ``import`` of a walker_dynamics module, at the top or inside a
function, read with ``ast``) has no circle: each module builds only on modules below it."""
import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / 'walker_dynamics'


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix('').parts
    return '.'.join(parts[:-1] if parts[-1] == '__init__' else parts)


def import_graph() -> dict[str, set[str]]:
    """Module → the walker_dynamics modules it imports (``from pkg import mod`` counts as ``pkg.mod``)."""
    modules = {module_name(path): path for path in PACKAGE.rglob('*.py')}
    graph = {}
    for name, path in modules.items():
        targets = set()
        for node in ast.walk(ast.parse(path.read_text(encoding='utf-8'))):
            if isinstance(node, ast.Import):
                targets |= {alias.name for alias in node.names if alias.name in modules}
            elif isinstance(node, ast.ImportFrom) and node.module in modules and not node.level:
                targets |= {f'{node.module}.{alias.name}' if f'{node.module}.{alias.name}' in modules
                            else node.module for alias in node.names}
        graph[name] = targets - {name}
    return graph


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One circle through each strongly connected group of more than one module (Tarjan)."""
    index, low, stack, on_stack, groups = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                groups.append(sorted(group))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return groups


def test_a_circle_is_found():
    assert circles({'a': {'b'}, 'b': {'c'}, 'c': {'a'}, 'd': {'a'}}) == [['a', 'b', 'c']]


def test_the_package_has_no_import_circle():
    assert circles(import_graph()) == []


BASE = 'walker_dynamics.parameters'
"""The one shared module below every layer (handle names, ParameterError, the number check, Spec)."""
MAY_IMPORT = {
    'kernels': set(),
    'model': {'kernels'},
    'engine': {'kernels', 'model'},
    'can': set(),
    'bags': {'kernels'},
    'helpers': {'kernels', 'model'},
    'interface': {'helpers', 'kernels', 'model', 'engine', 'can', 'bags'},
    'nodes': {'helpers', 'kernels', 'model', 'engine', 'can', 'bags', 'interface'},
    'tools': {'helpers', 'kernels', 'model', 'engine', 'can', 'bags', 'interface'},
}
"""Layer → the layers its modules may import (besides their own layer and BASE): every import points down.
'kernels' is the switch between compiled and interpreted kernels that model, engine and bags share (bags
import no model); 'helpers' are the other modules at the package's top (compiling, processes, scenario,
progress, ...); 'interface' is what nodes/ and tools/ share (topic names, message encoders and definitions,
parameter specs), so no tool imports nodes/."""
NOT_IN = {'rclpy': ('kernels', 'model', 'engine', 'can', 'helpers'),
          'can': ('kernels', 'model', 'engine', 'bags', 'helpers'), 'rosbags': ('kernels', 'model', 'engine', 'can'),
          'matplotlib': ('kernels', 'model', 'engine', 'can', 'bags', 'interface', 'nodes')}
"""Third-party package → the layers that must not import it (ROS message packages count as rclpy)."""


def layer(module: str) -> str:
    """The folder (layer) of a walker_dynamics module; 'helpers' for the modules at the package's top."""
    parts = module.split('.')
    return parts[1] if len(parts) > 1 and (PACKAGE / parts[1]).is_dir() else 'helpers'


def third_party(path: Path) -> set[str]:
    """The top-level names of the packages outside walker_dynamics that a file imports (ROS messages as rclpy)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(encoding='utf-8'))):
        if isinstance(node, ast.Import):
            names |= {alias.name.split('.')[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
            names.add(node.module.split('.')[0])
    return {'rclpy' if name.endswith('_msgs') else name for name in names} - {'walker_dynamics'}


def layer_violations(graph: dict[str, set[str]]) -> list[str]:
    """Every import of the graph that points up or sideways across the layers of MAY_IMPORT."""
    return sorted(f'{source} imports {target}' for source, targets in graph.items() for target in targets
                  if target != BASE and layer(target) != layer(source)
                  and layer(target) not in MAY_IMPORT[layer(source)])


def test_an_import_that_points_up_is_found():
    assert layer_violations({'walker_dynamics.model.terms': {'walker_dynamics.engine.rules', BASE},
                             'walker_dynamics.engine.rules': {'walker_dynamics.model.terms'}}) == [
        'walker_dynamics.model.terms imports walker_dynamics.engine.rules']


def test_an_import_of_the_model_by_the_bags_or_by_the_kernels_is_found():
    graph = {'walker_dynamics.bags.bulk': {'walker_dynamics.kernels.jit', 'walker_dynamics.model.frames'},
             'walker_dynamics.kernels.jit': {'walker_dynamics.model.layout'},
             'walker_dynamics.model.terms': {'walker_dynamics.kernels.jit'}}
    assert layer_violations(graph) == ['walker_dynamics.bags.bulk imports walker_dynamics.model.frames',
                                       'walker_dynamics.kernels.jit imports walker_dynamics.model.layout']


def test_an_import_of_a_node_by_a_tool_or_by_the_interface_is_found():
    graph = {'walker_dynamics.tools.demo.demo': {'walker_dynamics.nodes.loadcell_emulator',
                                                 'walker_dynamics.interface.messages'},
             'walker_dynamics.interface.model_parameters': {'walker_dynamics.nodes.node_main'},
             'walker_dynamics.nodes.model_node': {'walker_dynamics.nodes.node_main',
                                                  'walker_dynamics.interface.messages'}}
    assert layer_violations(graph) == [
        'walker_dynamics.interface.model_parameters imports walker_dynamics.nodes.node_main',
        'walker_dynamics.tools.demo.demo imports walker_dynamics.nodes.loadcell_emulator']


def test_every_import_points_down_the_layers_the_architecture_names():
    """kernels and can import no other layer, model only kernels, engine only model and kernels, bags only
    kernels (no model), the interface no node and no tool, nodes no tool, the tools no node (offline never
    goes through the ROS shell)."""
    assert layer_violations(import_graph()) == []


TOOL_JOBS = {'offline': set(), 'identify': {'offline'}, 'live': {'offline'}, 'demo': {'offline', 'live'},
             'tools': set()}
"""Subpackage (job) of tools/ → the jobs its modules may import: the whole-bag runs below, fitting and the live
tools on them, the demo on both; 'tools' are the modules at the top of tools/ (parameter_docs)."""


def tool_job(module: str) -> str:
    """The job (subpackage of tools/) of a tools module; 'tools' for the modules at the top of tools/."""
    parts = module.split('.')
    return parts[2] if len(parts) > 2 and (PACKAGE / 'tools' / parts[2]).is_dir() else 'tools'


def tool_job_violations(graph: dict[str, set[str]]) -> list[str]:
    """Every import of one tools module by another that points up or across the jobs of TOOL_JOBS."""
    return sorted(f'{source} imports {target}' for source, targets in graph.items() for target in targets
                  if layer(source) == layer(target) == 'tools' and tool_job(target) != tool_job(source)
                  and tool_job(target) not in TOOL_JOBS[tool_job(source)])


def test_an_import_of_a_tool_of_a_job_above_is_found():
    graph = {'walker_dynamics.tools.offline.batch': {'walker_dynamics.tools.identify.identify_cli',
                                                     'walker_dynamics.tools.offline.report'},
             'walker_dynamics.tools.demo.demo': {'walker_dynamics.tools.live.compare'}}
    assert tool_job_violations(graph) == [
        'walker_dynamics.tools.offline.batch imports walker_dynamics.tools.identify.identify_cli']


def test_the_tools_import_only_the_jobs_below_theirs():
    """offline imports no other tool; identify and live only offline; the demo only offline and live."""
    assert tool_job_violations(import_graph()) == []


def test_the_core_layers_import_no_ros_and_no_can():
    """The physics core, the rules and the CAN layer are ROS-free; only the shell and the bags touch rclpy."""
    found = sorted(f'{module_name(path)} imports {package}' for path in PACKAGE.rglob('*.py')
                   for package in third_party(path) if layer(module_name(path)) in NOT_IN.get(package, ()))
    assert found == []
