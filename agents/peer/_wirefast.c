/* bipform wire protocol, version 2: the step path of one float stream in one C call.
 *
 * The same bytes and verdicts as the pure-Python path of agents/peer/wire.py (FloatEncoder.encode,
 * FloatStream.verify), which stays the reference: this module only answers the usual case and
 * returns None for anything else, and the caller then takes the Python path, so every
 * rejected message is judged and counted there.
 *
 *   Sealer(keys, receivers, prefix, suffix, n).seal(k, *arrays) -> bytes | None
 *       header (prefix | k as u64 LE | suffix) | the arrays' float64 values | one entry per
 *       receiver r: r as u32 LE | HMAC-SHA256(keys[r], header | values); None when an array
 *       is not a C-contiguous float64 buffer, the values are not n, or k does not fit a u64.
 *   Checker(key, me, prefix, suffix, n).check(data) -> int | None
 *       k when data is a bytes object of the stream (n values, whole MAC entries) whose header
 *       matches prefix and suffix, which holds an entry for receiver me whose MAC verifies
 *       with key (constant-time compare) and whose n values are finite; None otherwise.
 *
 * HMAC-SHA256 (RFC 2104) with the inner and outer SHA-256 states of each key computed once,
 * on OpenSSL's SHA-256 (the library behind Python's hashlib here). Little-endian hosts only:
 * agents/peer/wire.py does not use this module elsewhere. VERSION is the layout's protocol
 * version; wire.py does not use a module of another version.
 */
#define PY_SSIZE_T_CLEAN
#define OPENSSL_SUPPRESS_DEPRECATED
#include <Python.h>
#include <math.h>
#include <openssl/crypto.h>
#include <openssl/sha.h>
#include <stdint.h>
#include <string.h>

#define HEADER_SIZE 36
#define TAG_SIZE 32
#define ENTRY_SIZE (4 + TAG_SIZE) /* receiver id (u32 LE) | HMAC-SHA256 */
#define WIRE_VERSION 2
#define PREFIX_SIZE 16 /* magic, version, kind, flags, sender, subject */
#define SUFFIX_SIZE 12 /* run tag, payload length */

typedef struct {
    SHA256_CTX inner, outer;
} hmac_key;

static int hmac_init(hmac_key *h, const unsigned char *key, Py_ssize_t len)
{
    unsigned char block[SHA256_CBLOCK], pad[SHA256_CBLOCK];
    memset(block, 0, sizeof block);
    if (len > SHA256_CBLOCK) {
        SHA256(key, (size_t)len, block);
    } else {
        memcpy(block, key, (size_t)len);
    }
    for (int i = 0; i < SHA256_CBLOCK; i++) pad[i] = block[i] ^ 0x36;
    if (!SHA256_Init(&h->inner) || !SHA256_Update(&h->inner, pad, sizeof pad)) return 0;
    for (int i = 0; i < SHA256_CBLOCK; i++) pad[i] = block[i] ^ 0x5c;
    if (!SHA256_Init(&h->outer) || !SHA256_Update(&h->outer, pad, sizeof pad)) return 0;
    OPENSSL_cleanse(block, sizeof block);
    OPENSSL_cleanse(pad, sizeof pad);
    return 1;
}

static void hmac_digest(const hmac_key *h, const unsigned char *msg, size_t n,
                        unsigned char out[SHA256_DIGEST_LENGTH])
{
    unsigned char inner[SHA256_DIGEST_LENGTH];
    SHA256_CTX c = h->inner;
    SHA256_Update(&c, msg, n);
    SHA256_Final(inner, &c);
    c = h->outer;
    SHA256_Update(&c, inner, sizeof inner);
    SHA256_Final(out, &c);
}

/* -- what Sealer and Checker share: the keys and the fixed header bytes of the stream ----- */
typedef struct {
    PyObject_HEAD
    hmac_key *keys;                  /* Sealer: one per receiver; Checker: one (its own) */
    unsigned char *ids;              /* the receivers' ids, u32 LE each */
    Py_ssize_t nkeys;
    unsigned char head[HEADER_SIZE]; /* bytes 16..23 (k) are filled per message */
    Py_ssize_t n;                    /* float64 values per message */
    Py_ssize_t end;                  /* HEADER_SIZE + 8 n: where the MAC entries start */
} Stream;

static void put_u32le(unsigned char *p, uint32_t v)
{
    for (int i = 0; i < 4; i++) p[i] = (unsigned char)(v >> (8 * i));
}

static int stream_setup(Stream *self, PyObject *keys, PyObject *ids, Py_buffer *prefix,
                        Py_buffer *suffix, Py_ssize_t n)
{
    if (prefix->len != PREFIX_SIZE || suffix->len != SUFFIX_SIZE) {
        PyErr_Format(PyExc_ValueError, "prefix must be %d bytes and suffix %d bytes",
                     PREFIX_SIZE, SUFFIX_SIZE);
        return 0;
    }
    if (n < 0 || n > (PY_SSIZE_T_MAX / 2 - HEADER_SIZE) / 8) {
        PyErr_SetString(PyExc_ValueError, "n must be a count of float64 values");
        return 0;
    }
    Py_ssize_t nk = PyList_Size(keys);
    if (nk < 0 || PyList_Size(ids) != nk || nk > 65536) {
        PyErr_SetString(PyExc_ValueError, "keys and receivers: two lists of the same length");
        return 0;
    }
    PyMem_Free(self->keys);
    PyMem_Free(self->ids);
    self->keys = PyMem_Malloc(sizeof(hmac_key) * (size_t)(nk ? nk : 1));
    self->ids = PyMem_Malloc(4 * (size_t)(nk ? nk : 1));
    self->nkeys = 0;
    if (self->keys == NULL || self->ids == NULL) {
        PyErr_NoMemory();
        return 0;
    }
    for (Py_ssize_t i = 0; i < nk; i++) {
        char *kb;
        Py_ssize_t kl;
        if (PyBytes_AsStringAndSize(PyList_GET_ITEM(keys, i), &kb, &kl) < 0) return 0;
        unsigned long r = PyLong_AsUnsignedLong(PyList_GET_ITEM(ids, i));
        if (r == (unsigned long)-1 && PyErr_Occurred()) return 0;
        if (r > 0xFFFFFFFFUL) {
            PyErr_SetString(PyExc_ValueError, "receiver ids are u32");
            return 0;
        }
        if (!hmac_init(&self->keys[i], (const unsigned char *)kb, kl)) {
            PyErr_SetString(PyExc_RuntimeError, "SHA-256 initialisation failed");
            return 0;
        }
        put_u32le(self->ids + 4 * i, (uint32_t)r);
        self->nkeys = i + 1;
    }
    memcpy(self->head, prefix->buf, PREFIX_SIZE);
    memset(self->head + PREFIX_SIZE, 0, 8);
    memcpy(self->head + PREFIX_SIZE + 8, suffix->buf, SUFFIX_SIZE);
    self->n = n;
    self->end = HEADER_SIZE + 8 * n;
    return 1;
}

/* Sealer(keys, receivers, prefix, suffix, n) */
static int sealer_init(Stream *self, PyObject *args, PyObject *kwds)
{
    static char *kwlist[] = {"keys", "receivers", "prefix", "suffix", "n", NULL};
    PyObject *keys, *ids;
    Py_buffer prefix, suffix;
    Py_ssize_t n;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "O!O!y*y*n", kwlist, &PyList_Type, &keys,
                                     &PyList_Type, &ids, &prefix, &suffix, &n))
        return -1;
    int ok = stream_setup(self, keys, ids, &prefix, &suffix, n);
    PyBuffer_Release(&prefix);
    PyBuffer_Release(&suffix);
    return ok ? 0 : -1;
}

/* Checker(key, me, prefix, suffix, n) */
static int checker_init(Stream *self, PyObject *args, PyObject *kwds)
{
    static char *kwlist[] = {"key", "me", "prefix", "suffix", "n", NULL};
    PyObject *key, *me;
    Py_buffer prefix, suffix;
    Py_ssize_t n;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "O!Oy*y*n", kwlist, &PyBytes_Type, &key, &me,
                                     &prefix, &suffix, &n))
        return -1;
    PyObject *keys = PyList_New(1), *ids = PyList_New(1);
    int ok = 0;
    if (keys != NULL && ids != NULL) {
        Py_INCREF(key);
        PyList_SET_ITEM(keys, 0, key);
        Py_INCREF(me);
        PyList_SET_ITEM(ids, 0, me);
        ok = stream_setup(self, keys, ids, &prefix, &suffix, n);
    }
    Py_XDECREF(keys);
    Py_XDECREF(ids);
    PyBuffer_Release(&prefix);
    PyBuffer_Release(&suffix);
    return ok ? 0 : -1;
}

static void stream_dealloc(Stream *self)
{
    if (self->keys != NULL) {
        OPENSSL_cleanse(self->keys, sizeof(hmac_key) * (size_t)(self->nkeys ? self->nkeys : 1));
        PyMem_Free(self->keys);
    }
    PyMem_Free(self->ids);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static void put_u64le(unsigned char *p, uint64_t v)
{
    for (int i = 0; i < 8; i++) p[i] = (unsigned char)(v >> (8 * i));
}

static uint64_t get_u64le(const unsigned char *p)
{
    uint64_t v = 0;
    for (int i = 7; i >= 0; i--) v = (v << 8) | p[i];
    return v;
}

static int is_float64_buffer(const Py_buffer *b)
{
    if (b->itemsize != 8 || b->format == NULL) return 0;
    const char *f = b->format;
    if (*f == '<' || *f == '=' || *f == '@') f++;
    return f[0] == 'd' && f[1] == '\0';
}

/* -- Sealer ------------------------------------------------------------------------------ */
static PyObject *sealer_seal(Stream *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs < 1) {
        PyErr_SetString(PyExc_TypeError, "seal(k, *arrays)");
        return NULL;
    }
    if (self->end == 0) {
        PyErr_SetString(PyExc_RuntimeError, "Sealer was not initialised");
        return NULL;
    }
    uint64_t k = PyLong_AsUnsignedLongLong(args[0]);
    if (k == (uint64_t)-1 && PyErr_Occurred()) {
        PyErr_Clear();
        Py_RETURN_NONE;
    }
    Py_ssize_t end = self->end;
    PyObject *out = PyBytes_FromStringAndSize(NULL, end + ENTRY_SIZE * self->nkeys);
    if (out == NULL) return NULL;
    unsigned char *p = (unsigned char *)PyBytes_AS_STRING(out);
    memcpy(p, self->head, HEADER_SIZE);
    put_u64le(p + PREFIX_SIZE, k);
    Py_ssize_t at = HEADER_SIZE;
    for (Py_ssize_t i = 1; i < nargs; i++) {
        if (args[i] == Py_None) continue;
        Py_buffer b;
        if (PyObject_GetBuffer(args[i], &b, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) {
            PyErr_Clear();
            goto python_path;
        }
        int usable = is_float64_buffer(&b) && b.len <= end - at;
        if (usable) {
            memcpy(p + at, b.buf, (size_t)b.len);
            at += b.len;
        }
        PyBuffer_Release(&b);
        if (!usable) goto python_path;
    }
    if (at != end) goto python_path;
    for (Py_ssize_t r = 0; r < self->nkeys; r++) {
        unsigned char *entry = p + end + ENTRY_SIZE * r;
        memcpy(entry, self->ids + 4 * r, 4);
        hmac_digest(&self->keys[r], p, (size_t)end, entry + 4);
    }
    return out;
python_path:
    Py_DECREF(out);
    Py_RETURN_NONE;
}

static PyMethodDef sealer_methods[] = {
    {"seal", (PyCFunction)(void (*)(void))sealer_seal, METH_FASTCALL,
     "seal(k, *arrays) -> the signed message of step k, or None (take the Python path)"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject SealerType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "bipform.agents.peer._wirefast.Sealer",
    .tp_basicsize = sizeof(Stream),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Sealer(keys, receivers, prefix, suffix, n): signs the float messages of one "
              "stream, one MAC per receiver",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)sealer_init,
    .tp_dealloc = (destructor)stream_dealloc,
    .tp_methods = sealer_methods,
};

/* -- Checker ----------------------------------------------------------------------------- */
static PyObject *checker_check(Stream *self, PyObject *data)
{
    if (self->end == 0 || self->nkeys != 1 || !PyBytes_CheckExact(data)) Py_RETURN_NONE;
    Py_ssize_t size = PyBytes_GET_SIZE(data), end = self->end;
    if (size < end + ENTRY_SIZE || (size - end) % ENTRY_SIZE != 0) Py_RETURN_NONE;
    const unsigned char *p = (const unsigned char *)PyBytes_AS_STRING(data);
    if (memcmp(p, self->head, PREFIX_SIZE) != 0 ||
        memcmp(p + PREFIX_SIZE + 8, self->head + PREFIX_SIZE + 8, SUFFIX_SIZE) != 0)
        Py_RETURN_NONE;
    const unsigned char *mine = NULL;
    for (Py_ssize_t at = end; at < size; at += ENTRY_SIZE) {
        if (memcmp(p + at, self->ids, 4) == 0) {
            mine = p + at + 4;
            break;
        }
    }
    if (mine == NULL) Py_RETURN_NONE;
    unsigned char tag[SHA256_DIGEST_LENGTH];
    hmac_digest(&self->keys[0], p, (size_t)end, tag);
    if (CRYPTO_memcmp(tag, mine, TAG_SIZE) != 0) Py_RETURN_NONE;
    for (Py_ssize_t i = 0; i < self->n; i++) {
        double v;
        memcpy(&v, p + HEADER_SIZE + 8 * i, 8);
        if (!isfinite(v)) Py_RETURN_NONE;
    }
    return PyLong_FromUnsignedLongLong(get_u64le(p + PREFIX_SIZE));
}

static PyMethodDef checker_methods[] = {
    {"check", (PyCFunction)checker_check, METH_O,
     "check(data) -> k of a usual, authentic message of the stream, or None"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject CheckerType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "bipform.agents.peer._wirefast.Checker",
    .tp_basicsize = sizeof(Stream),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Checker(key, me, prefix, suffix, n): checks receiver me's MAC of the float "
              "messages of one stream",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)checker_init,
    .tp_dealloc = (destructor)stream_dealloc,
    .tp_methods = checker_methods,
};

/* -- module ------------------------------------------------------------------------------ */
static PyObject *hmac_sha256(PyObject *mod, PyObject *const *args, Py_ssize_t nargs)
{
    (void)mod;
    Py_buffer key, msg;
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "hmac_sha256(key, msg)");
        return NULL;
    }
    if (PyObject_GetBuffer(args[0], &key, PyBUF_SIMPLE) < 0) return NULL;
    if (PyObject_GetBuffer(args[1], &msg, PyBUF_SIMPLE) < 0) {
        PyBuffer_Release(&key);
        return NULL;
    }
    hmac_key h;
    unsigned char out[SHA256_DIGEST_LENGTH];
    int ok = hmac_init(&h, key.buf, key.len);
    if (ok) hmac_digest(&h, msg.buf, (size_t)msg.len, out);
    OPENSSL_cleanse(&h, sizeof h);
    PyBuffer_Release(&key);
    PyBuffer_Release(&msg);
    if (!ok) {
        PyErr_SetString(PyExc_RuntimeError, "SHA-256 initialisation failed");
        return NULL;
    }
    return PyBytes_FromStringAndSize((const char *)out, sizeof out);
}

static PyMethodDef module_methods[] = {
    {"hmac_sha256", (PyCFunction)(void (*)(void))hmac_sha256, METH_FASTCALL,
     "hmac_sha256(key, msg) -> the 32-byte tag (as this module computes it; for tests)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT,
    .m_name = "_wirefast",
    .m_doc = "The step path of bipform's float streams in C (see agents/peer/wire.py).",
    .m_size = -1,
    .m_methods = module_methods,
};

PyMODINIT_FUNC PyInit__wirefast(void)
{
    if (PyType_Ready(&SealerType) < 0 || PyType_Ready(&CheckerType) < 0) return NULL;
    PyObject *m = PyModule_Create(&module);
    if (m == NULL) return NULL;
    if (PyModule_AddIntConstant(m, "VERSION", WIRE_VERSION) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    Py_INCREF(&SealerType);
    if (PyModule_AddObject(m, "Sealer", (PyObject *)&SealerType) < 0) {
        Py_DECREF(&SealerType);
        Py_DECREF(m);
        return NULL;
    }
    Py_INCREF(&CheckerType);
    if (PyModule_AddObject(m, "Checker", (PyObject *)&CheckerType) < 0) {
        Py_DECREF(&CheckerType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
