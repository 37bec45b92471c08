"""C from the Python cores' source: the native FMUs' equations, generated, never written twice.

A restricted subset of Python is translated (see ``docs/native-fmus.md``):
float and int arithmetic, comparisons, ``if``/``elif``/``else``, ``for _ in
range(...)``, ``while``, locals, ``self.x`` as struct fields, ``math.*`` as
libm, calls of the core's own methods, module functions and inner cores.
Every operation is fully parenthesised, so C evaluates in Python's order.
Anything outside the subset is a :class:`TranslationError` naming the line.
"""

import ast
import inspect
import math
import textwrap

__all__ = ["TranslationError", "Field", "translate"]

_MATH = {"sin", "cos", "tan", "tanh", "atan", "sqrt", "exp", "log", "pow", "fabs"}
_BINARY = {ast.Add: "+", ast.Sub: "-", ast.Mult: "*", ast.Div: "/", ast.FloorDiv: "/"}
_COMPARE = {ast.Lt: "<", ast.LtE: "<=", ast.Gt: ">", ast.GtE: ">=", ast.Eq: "==", ast.NotEq: "!="}


_C_PARAM = {"double": "double", "int": "int", "list": "double *"}
_ANNOTATION = {"float": "double", "int": "int", "list": ("array", None)}


class TranslationError(ValueError):
    """Python source outside the subset the translator knows."""


class Field:
    """A struct field of a core: a scalar (``ctype``), an array (``length``: a C expression over
    ``self``, ``capacity``: its size) or an inner core (``core``: its :class:`Core` subclass)."""

    def __init__(self, ctype, length=None, capacity=None, core=None, prefix=None):
        self.ctype, self.length, self.capacity, self.core, self.prefix = ctype, length, capacity, core, prefix


def c_name(attribute):
    """The struct field of a core attribute: its name without a leading underscore."""
    return attribute.lstrip("_")


def _literal(value):
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, int):
        return str(value)
    text = repr(float(value))
    if not math.isfinite(value):
        raise TranslationError(f"non-finite constant {text}")
    return text if any(ch in text for ch in ".e") else text + ".0"


class _Function:
    """The translation of one function (a method, or a module function with ``self`` absent)."""

    def __init__(self, unit, name, node, entry, params, method):
        self.unit, self.name, self.node, self.entry, self.method = unit, name, node, entry, method
        self.public = False
        self.in_test = 0
        self.params = params  # name -> type
        self.locals = {}  # name -> (kind, C declaration or None)
        self.returns = None  # None, a type, or a tuple of types
        self.aliases = {}
        self.loop = 0

    def fail(self, node, what):
        raise TranslationError(f"{self.unit.where}: {self.name}, line {getattr(node, 'lineno', '?')}: {what}")

    # ---- expressions: (C text, kind): "double", "int", "void", ("array", C length), ("core", Field)
    def expr(self, node):
        method = getattr(self, "_e_" + type(node).__name__, None)
        if method is None:
            self.fail(node, f"{type(node).__name__} is not in the translated subset")
        return method(node)

    def _e_Constant(self, node):
        if isinstance(node.value, bool) or isinstance(node.value, int):
            return _literal(node.value), "int"
        if isinstance(node.value, float):
            return _literal(node.value), "double"
        self.fail(node, f"constant {node.value!r}")

    def _e_Name(self, node):
        name = node.id
        if name in self.locals:
            return name, self.locals[name][0]
        if name in self.params:
            return name, self.params[name]
        value = self.unit.globals.get(name)
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return self._e_Constant(ast.Constant(value))
        self.fail(node, f"unknown name {name}")

    def _e_Attribute(self, node):
        if isinstance(node.value, ast.Name) and node.value.id == "math":
            if node.attr in ("pi", "e"):
                return _literal(getattr(math, node.attr)), "double"
            self.fail(node, f"math.{node.attr}")
        base, kind = self._object(node.value)
        field = self._field(node, kind, node.attr)
        text = f"{base}->{c_name(node.attr)}"
        if field.length is not None:
            return text, ("array", field.length.replace("self->", f"{base}->"))
        if field.core is not None:
            return f"(&{text})", ("core", field)
        return text, self._scalar(field.ctype)

    @staticmethod
    def _scalar(ctype):
        return "double" if ctype == "double" else "int"

    def _object(self, node):
        """A core object: ``self`` or a local bound to an inner core; ``(C pointer, fields)``."""
        if isinstance(node, ast.Name) and node.id == "self" and self.unit.fields is not None:
            return "self", self.unit.fields
        kind = self.locals.get(getattr(node, "id", None), (None,))[0]
        if isinstance(kind, tuple) and kind[0] == "core":
            return node.id, kind[1].core
        if isinstance(node, ast.Attribute):
            text, kind = self.expr(node)
            if isinstance(kind, tuple) and kind[0] == "core":
                return text, kind[1].core
        self.fail(node, "attributes only of self or of an inner core")

    def _field(self, node, fields, attribute):
        fields = fields if isinstance(fields, dict) else self.unit.inner_fields[fields]
        if attribute not in fields:
            self.fail(node, f"self.{attribute} is not a field of the C struct")
        return fields[attribute]

    def _e_BinOp(self, node):
        op = _BINARY.get(type(node.op))
        if op is None:
            self.fail(node, f"operator {type(node.op).__name__}")
        left, lt = self.expr(node.left)
        right, rt = self.expr(node.right)
        if isinstance(node.op, ast.FloorDiv):
            if lt != "int" or rt != "int":
                self.fail(node, "// only of ints (of non-negative ones)")
            return f"({left} / {right})", "int"
        if op == "/" and lt == "int" and rt == "int":
            return f"((double){left} / (double){right})", "double"
        return f"({left} {op} {right})", "int" if lt == rt == "int" else "double"

    def _e_UnaryOp(self, node):
        if isinstance(node.op, ast.Not):
            return f"(!{self.test(node.operand)})", "int"
        operand, kind = self.expr(node.operand)
        if isinstance(node.op, ast.USub):
            return f"(-{operand})", kind
        self.fail(node, f"unary {type(node.op).__name__}")

    def _e_Compare(self, node):
        parts = []
        left = self.expr(node.left)[0]
        for op, comparator in zip(node.ops, node.comparators):
            if type(op) not in _COMPARE:
                self.fail(node, f"comparison {type(op).__name__}")
            right = self.expr(comparator)[0]
            parts.append(f"({left} {_COMPARE[type(op)]} {right})")
            left = right
        return (parts[0] if len(parts) == 1 else "(" + " && ".join(parts) + ")"), "int"

    def test(self, node):
        """A condition: where ``and``/``or`` may stand (C's 0 or 1 is their truth, not their value)."""
        self.in_test += 1
        try:
            return self.expr(node)[0]
        finally:
            self.in_test -= 1

    def _e_BoolOp(self, node):
        if not self.in_test:
            self.fail(node, "and/or only in a condition (C gives 0 or 1, Python an operand)")
        op = " && " if isinstance(node.op, ast.And) else " || "
        return "(" + op.join(self.expr(value)[0] for value in node.values) + ")", "int"

    def _e_IfExp(self, node):
        body, bt = self.expr(node.body)
        other, ot = self.expr(node.orelse)
        return f"({self.test(node.test)} ? {body} : {other})", "int" if bt == ot == "int" else "double"

    def _e_Subscript(self, node):
        base, kind = self.expr(node.value)
        if not isinstance(kind, tuple):
            self.fail(node, "subscript of a non-list")
        index, it = self.expr(node.slice)
        if it != "int":
            self.fail(node, "a list index must be an int")
        return f"{base}[{index}]", "double"

    def _e_Call(self, node):
        func = node.func
        if node.keywords:
            self.fail(node, "keyword arguments")
        if isinstance(func, ast.Name) and func.id == "getattr":
            return self._numbered(node)
        args = [self.expr(arg) for arg in node.args]
        if isinstance(func, ast.Attribute) and isinstance(func.value, ast.Name) and func.value.id == "math":
            return self._math(node, func.attr, args)
        if isinstance(func, ast.Name):
            if func.id in self.aliases:
                return self._math(node, self.aliases[func.id], args)
            if func.id == "abs" and len(args) == 1:
                return (f"fabs({args[0][0]})", "double") if args[0][1] == "double" else self.fail(node, "abs of int")
            if func.id == "float" and len(args) == 1:
                return f"((double){args[0][0]})", "double"
            if func.id == "getattr":
                return self._numbered(node)
            if func.id == "len" and len(args) == 1 and isinstance(args[0][1], tuple):
                return f"({args[0][1][1]})", "int"
            target = self.unit.function(func.id, None, node)
            return self._call(node, target, None, args)
        if isinstance(func, ast.Attribute):
            base, fields = self._object(func.value)
            if base == "self" and func.attr in self.unit.external:
                return f"{self.unit.prefix}_{func.attr.lstrip('_')}({', '.join(['self'] + [a for a, _ in args])})", \
                    "external"
            if base == "self":
                target = self.unit.function(func.attr, "self", node)
                return self._call(node, target, "self", args)
            field = self.locals[func.value.id][0][1]
            if func.attr != "step":
                self.fail(node, "of an inner core only its step is called")
            return f"{field.prefix}_py_step({', '.join([base] + [a for a, _ in args])})", "void"
        self.fail(node, "this call")

    def _numbered(self, node):
        """``getattr(self, f"name_{i}")``, one of the numbered fields ``name_1``, ``name_2``, ...: an
        element of the array of them (``i`` in range, as the parameters' ranges make it)."""
        args = node.args
        if not (len(args) == 2 and isinstance(args[0], ast.Name) and args[0].id == "self"
                and isinstance(args[1], ast.JoinedStr) and len(args[1].values) == 2
                and isinstance(args[1].values[0], ast.Constant) and isinstance(args[1].values[1], ast.FormattedValue)):
            self.fail(node, 'getattr only as getattr(self, f"name_{i}")')
        stem = args[1].values[0].value
        numbers = sorted(int(name[len(stem):]) for name in self.unit.fields
                         if name.startswith(stem) and name[len(stem):].isdigit())
        if not numbers or numbers != list(range(1, len(numbers) + 1)):
            self.fail(node, f"no fields {stem}1, {stem}2, ...")
        index, kind = self.expr(args[1].values[1].value)
        if kind != "int":
            self.fail(node, "the number of a field must be an int")
        ctype = self.unit.fields[f"{stem}1"].ctype
        elements = ", ".join(["0"] + [f"self->{stem}{n}" for n in numbers])
        return f"(({ctype}[]){{{elements}}})[{index}]", self._scalar(ctype)

    def _math(self, node, name, args):
        if name == "ceil" and len(args) == 1:
            return f"((long long)ceil({args[0][0]}))", "int"
        if name not in _MATH:
            self.fail(node, f"math.{name}")
        return f"{name}({', '.join(a for a, _ in args)})", "double"

    def _call(self, node, target, owner, args, outs=()):
        if len(args) != len(target.params):
            self.fail(node, f"{target.name} takes {len(target.params)} arguments")
        texts = ([owner] if owner else []) + [a for a, _ in args] + [f"&{out}" for out in outs]
        if isinstance(target.returns, tuple) and not outs:
            self.fail(node, f"{target.name} returns {len(target.returns)} values: unpack them")
        return f"{target.c_name}({', '.join(texts)})", target.returns or "void"

    # ---- statements: lists of C lines
    def block(self, body, depth):
        lines = []
        for statement in body:
            method = getattr(self, "_s_" + type(statement).__name__, None)
            if method is None:
                self.fail(statement, f"{type(statement).__name__} is not in the translated subset")
            lines += ["    " * depth + line if line else line for line in method(statement, depth)]
        return lines

    def _declare(self, node, name, kind, decl=None):
        """A local of ``kind``; ``decl`` its C declaration when it is not the kind's pointer or number."""
        old = self.locals.get(name)
        if name in self.params:
            if self.params[name] != kind and not (self.params[name] == "double" and kind == "int"):
                self.fail(node, f"{name} changes type")
            return
        if old is None:
            self.locals[name] = (kind, decl)
        elif old[0] != kind and not (old[0] == "double" and kind == "int"):
            self.fail(node, f"{name} is {old[0]}, assigned {kind}")

    def _s_Expr(self, node, depth):
        if isinstance(node.value, ast.Constant) and isinstance(node.value.value, str):
            return []  # a docstring
        text, kind = self.expr(node.value)
        if kind == "external":  # hand-written C: nonzero if it failed
            if not self.entry:
                self.fail(node, "hand-written methods are called only from setup or step")
            return [f"if ({text})", "    return 1;"]
        return [text + ";"]

    def _s_Assign(self, node, depth):
        if len(node.targets) != 1:
            self.fail(node, "chained assignment")
        target = node.targets[0]
        if isinstance(target, ast.Tuple):
            return self._unpack(node, target, node.value)
        value = node.value
        if isinstance(target, ast.Name) and isinstance(value, ast.Attribute) and isinstance(value.value, ast.Name) \
                and value.value.id == "math" and value.attr in _MATH | {"ceil"}:
            self.aliases[target.id] = value.attr
            return []
        if isinstance(value, ast.Subscript) and isinstance(value.slice, ast.Slice) and not (
                value.slice.lower or value.slice.upper or value.slice.step):
            # a copy of a list: a local array
            text, kind = self.expr(value.value)
            if not isinstance(target, ast.Name) or not isinstance(kind, tuple):
                self.fail(node, "a copy [:] only of a list into a local")
            self._declare(node, target.id, kind, f"double {target.id}[{self.unit.capacity_of(text)}];")
            return [f"memcpy({target.id}, {text}, sizeof {target.id});"]
        if isinstance(target, ast.Attribute) and isinstance(value, ast.BinOp) and isinstance(value.left, ast.List):
            return self._assign_attribute(node, target, value)
        text, kind = self.expr(value)
        if isinstance(target, ast.Name):
            if kind == "void":
                self.fail(node, "a value of nothing")
            self._declare(node, target.id, kind)
            return [f"{target.id} = {text};"]
        if isinstance(target, ast.Attribute):
            return self._assign_attribute(node, target, value, (text, kind))
        if isinstance(target, ast.Subscript):
            return [f"{self.expr(target)[0]} = {text};"]
        self.fail(node, "this assignment")

    def _assign_attribute(self, node, target, value, computed=None):
        left, lt = self.expr(target)
        if isinstance(lt, tuple) and isinstance(value, ast.BinOp) and isinstance(value.op, ast.Mult) \
                and isinstance(value.left, ast.List) and len(value.left.elts) == 1:
            # [x] * n: the whole array x (what lies beyond the length stays x too)
            fill = self.expr(value.left.elts[0])[0]
            self.loop += 1
            name = f"_i{self.loop}"
            self._declare(node, name, "int")
            return [f"for ({name} = 0; {name} < (long long)(sizeof {left} / sizeof {left}[0]); {name}++)",
                    f"    {left}[{name}] = {fill};"]
        text, kind = computed or self.expr(value)
        if isinstance(lt, tuple):  # a list field replaced by a local array: copy it in
            return [f"memcpy({left}, {text}, sizeof {left});"]
        return [f"{left} = {text};"]

    def _unpack(self, node, target, value):
        if not (isinstance(value, ast.Call)):
            self.fail(node, "tuple assignment only from a call of a function that returns a tuple")
        names = []
        for element in target.elts:
            if not isinstance(element, ast.Name):
                self.fail(node, "unpack only into locals")
            names.append(element.id)
        func = value.func
        if isinstance(func, ast.Attribute) and isinstance(func.value, ast.Name) and func.value.id == "self":
            callee, owner = self.unit.function(func.attr, "self", node), "self"
        elif isinstance(func, ast.Name):
            callee, owner = self.unit.function(func.id, None, node), None
        else:
            self.fail(node, "this call")
        if not isinstance(callee.returns, tuple) or len(callee.returns) != len(names):
            self.fail(node, f"{callee.name} does not return {len(names)} values")
        for name, kind in zip(names, callee.returns):
            self._declare(node, name, kind)
        args = [self.expr(arg) for arg in value.args]
        return [self._call(node, callee, owner, args, outs=names)[0] + ";"]

    def _s_AugAssign(self, node, depth):
        op = _BINARY.get(type(node.op))
        if op is None or isinstance(node.op, ast.FloorDiv):
            self.fail(node, f"operator {type(node.op).__name__}=")
        binary = ast.BinOp(left=ast.Name(node.target.id, ast.Load()) if isinstance(node.target, ast.Name)
                           else node.target, op=node.op, right=node.value)
        ast.copy_location(binary, node)
        return self._s_Assign(ast.copy_location(ast.Assign(targets=[node.target], value=binary), node), depth)

    def _s_If(self, node, depth):
        lines = [f"if ({self.test(node.test)}) {{", *self.block(node.body, 1)]
        orelse = node.orelse
        while len(orelse) == 1 and isinstance(orelse[0], ast.If):
            lines += [f"}} else if ({self.test(orelse[0].test)}) {{", *self.block(orelse[0].body, 1)]
            orelse = orelse[0].orelse
        if orelse:
            lines += ["} else {", *self.block(orelse, 1)]
        return lines + ["}"]

    def _s_For(self, node, depth):
        call = node.iter
        if node.orelse or not (isinstance(call, ast.Call) and isinstance(call.func, ast.Name)
                               and call.func.id == "range" and 1 <= len(call.args) <= 3):
            self.fail(node, "for only over range(n), range(a, b) or range(a, b, step)")
        if not isinstance(node.target, ast.Name):
            self.fail(node, "for with one loop variable")
        bounds = [self.expr(arg) for arg in call.args]
        if any(kind != "int" for _, kind in bounds):
            self.fail(node, "range of ints")
        low, high = ("0", bounds[0][0]) if len(bounds) == 1 else (bounds[0][0], bounds[1][0])
        step = "++"
        if len(call.args) == 3:
            if not (isinstance(call.args[2], ast.Constant) and isinstance(call.args[2].value, int)
                    and call.args[2].value > 0):
                self.fail(node, "a range's step must be a positive int constant")
            step = f" += {call.args[2].value}"
        name = node.target.id
        self.loop += 1
        if name == "_":
            name = f"_i{self.loop}"
        self._declare(node, name, "int")
        setup = []
        if not high.lstrip("-").isdigit():  # Python evaluates the bound once
            end = f"_end{self.loop}"
            self._declare(node, end, "int")
            setup, high = [f"{end} = {high};"], end
        return [*setup, f"for ({name} = {low}; {name} < {high}; {name}{step}) {{", *self.block(node.body, 1), "}"]

    def _s_While(self, node, depth):
        if node.orelse:
            self.fail(node, "while ... else")
        test = node.test
        head = "for (;;) {" if isinstance(test, ast.Constant) and test.value is True else \
            f"while ({self.test(test)}) {{"
        return [head, *self.block(node.body, 1), "}"]

    def _s_Break(self, node, depth):
        return ["break;"]

    def _s_Continue(self, node, depth):
        return ["continue;"]

    def _s_Pass(self, node, depth):
        return []

    def _s_Raise(self, node, depth):
        if not self.entry:
            self.fail(node, "raise only in setup or step")
        return ["return 1;"]

    def _s_Return(self, node, depth):
        if self.entry:
            if node.value is not None:
                self.fail(node, "setup and step return nothing")
            return ["return 0;"]
        if node.value is None:
            return ["return;"]
        if isinstance(node.value, ast.Tuple):
            values = [self.expr(element) for element in node.value.elts]
            kinds = tuple(kind for _, kind in values)
            self._returns(node, kinds)
            return ["{", *[f"    *r{i} = {text};" for i, (text, _) in enumerate(values)], "    return;", "}"]
        text, kind = self.expr(node.value)
        self._returns(node, kind)
        return [f"return {text};"]

    def _returns(self, node, kinds):
        if isinstance(kinds, tuple):
            kinds = tuple("double" for _ in kinds)  # out-parameters are doubles
        elif kinds not in ("double", "int"):
            self.fail(node, f"a return of type {kinds}")
        if self.returns is None:
            self.returns = kinds
        elif self.returns != kinds and not (self.returns in ("double", "int") and kinds in ("double", "int")):
            self.fail(node, "returns of different kinds")
        elif self.returns == "int" and kinds == "double":
            self.returns = "double"

    # ---- the function
    @property
    def c_name(self):
        if self.entry:
            return f"{self.unit.prefix}_py_{self.name.lstrip('_')}"
        if self.method:
            return f"{self.unit.prefix}_{self.name.lstrip('_')}"
        return f"{self.unit.prefix}_fn_{self.name.lstrip('_')}"

    def translate(self):
        self.body = self.block(self.node.body, 1)

    def prototype(self):
        params = [f"{self.unit.struct} *self"] if self.method else []
        params += [f"{_C_PARAM[kind if isinstance(kind, str) else 'list']} {name}" for name, kind in self.params.items()]
        if isinstance(self.returns, tuple):
            params += [f"double *r{i}" for i in range(len(self.returns))]
            result = "void"
        elif self.entry:
            result = "int"
        else:
            result = {"double": "double", "int": "int", None: "void"}[self.returns]
        static = "" if self.entry or self.public else "static "
        return f"{static}{result} {self.c_name}({', '.join(params) or 'void'})"

    def text(self):
        declarations = []
        for name, (kind, decl) in self.locals.items():
            if decl is None:
                decl = {"double": f"double {name};", "int": f"long long {name};"}.get(kind)
            if decl is None and kind[0] == "array":
                decl = f"double *{name};"
            if decl is None:
                decl = f"{kind[1].ctype} *{name};"
            declarations.append("    " + decl)
        unused = [f"    (void){name};" for name in self.params]  # C may not use what raise used
        tail = ["    return 0;"] if self.entry else []
        return "\n".join([self.prototype(), "{", *declarations, *unused, *self.body, *tail, "}", ""])


class _Unit:
    """The translation of one core class: its methods, and the module functions they call."""

    def __init__(self, core_class, struct, prefix, fields, inner_fields, external, sources):
        self.core_class, self.struct, self.prefix, self.fields = core_class, struct, prefix, fields
        self.external, self.sources = set(external), sources or {}
        self.inner_fields = inner_fields
        module = inspect.getmodule(core_class)
        self.globals = vars(module)
        self.where = module.__name__
        self.methods = {}
        self.done = {}
        self.order = []
        for klass in reversed(core_class.__mro__):
            for name, value in vars(klass).items():
                if inspect.isfunction(value):
                    self.methods[name] = value

    def capacity_of(self, text):
        for name, field in self.fields.items():
            if f"self->{c_name(name)}" == text:
                return field.capacity
        raise TranslationError(f"no capacity known for {text}")

    def function(self, name, owner, node, entry=False, params=None):
        key = (owner, name)
        if key in self.done:
            return self.done[key]
        if owner == "self" and name in self.sources:
            return self.from_node(_source_node(self.sources[name], name), name, owner, entry, params)
        if owner == "self":
            if name not in self.methods:
                raise TranslationError(f"{self.where}: no method {name}")
            func = self.methods[name]
        else:
            func = self.globals.get(name)
            if not inspect.isfunction(func):
                raise TranslationError(f"{self.where}: line {getattr(node, 'lineno', '?')}: unknown function {name}")
        tree = ast.parse(textwrap.dedent(inspect.getsource(func)))
        return self.from_node(tree.body[0], name, owner, entry, params)

    def from_node(self, node, name, owner, entry=False, params=None):
        args = node.args.args[1:] if owner == "self" else node.args.args
        if params is None:
            params = {arg.arg: _ANNOTATION.get(getattr(arg.annotation, "id", "float")) for arg in args}
            if None in params.values():
                raise TranslationError(f"{self.where}: {name}: parameters are float, int or list")
        function = _Function(self, name, node, entry, params, owner == "self")
        self.done[(owner, name)] = function
        function.translate()
        self.order.append(function)
        return function


def _source_node(source, name):
    tree = ast.parse(textwrap.dedent(source))
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef) and node.name == name:
            return node
    raise TranslationError(f"no function {name} in the source")


def translate(core_class, struct, prefix, fields, entries, inner_fields=None, sources=None, external=(),
              functions=()):
    """C definitions of ``entries`` (method names with their parameter names, e.g. ``{"step": ("t", "h")}``)
    of ``core_class`` and of everything they call, as static functions ``<prefix>_<method>``.

    ``fields`` maps each attribute the methods use to its :class:`Field`.  ``sources`` may give
    methods' source texts instead of the class's own (to translate a changed equation);
    ``external`` methods are hand-written C (``<prefix>_<name>(self)``); ``functions`` are module
    functions translated as public C functions too (their prototypes in the result's third item).
    Returns ``(c_text, {entry: c_function_name}, [prototypes])``.
    """
    unit = _Unit(core_class, struct, prefix, fields, inner_fields or {}, external, sources)
    names = {}
    for entry, params in entries.items():
        names[entry] = unit.function(entry, "self", None, True, {p: "double" for p in params}).c_name
    public = []
    for name in functions:
        function = unit.function(name, None, None)
        function.public = True
        public.append(function.prototype() + ";")
    # Callees are finished before their callers: prototypes first keeps the order irrelevant.
    texts = [f.prototype() + ";" for f in unit.order] + [""] + [f.text() for f in unit.order]
    return "\n".join(texts), names, public
