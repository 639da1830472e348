/*
 * LD_PRELOAD shim for Debian's linux.uml on CPUs with a large XSAVE area (AMX, some
 * AVX-512 hosts).
 *
 * UML restores a guest thread's FPU state with
 *     ptrace(PTRACE_SETREGSET, pid, NT_X86_XSTATE, &iov)
 * using the XSAVE size it was built/booted with (e.g. 2,696 bytes), but the host kernel
 * only accepts a buffer of exactly its own full user XSAVE size (e.g. 11,008 bytes) and
 * answers EFAULT otherwise -> "ptrace set fp regs failed, errno = 14" and a panic at init.
 *
 * Fix: for that one request, learn the host's size once (PTRACE_GETREGSET into a big
 * buffer reports it in iov_len), copy UML's buffer into a zero-padded buffer of that size
 * and pass it on.  The zero tail is state for features UML guests never enable (AMX
 * tiles), and XSTATE_BV in the header (inside UML's part) keeps them in init state.
 * Every other ptrace call goes straight through.
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <errno.h>
#include <stdarg.h>
#include <stdlib.h>
#include <string.h>
#include <sys/ptrace.h>
#include <sys/types.h>
#include <sys/uio.h>

#ifndef NT_X86_XSTATE
#define NT_X86_XSTATE 0x202
#endif
#define PROBE_SIZE (1 << 16)

typedef long (*ptrace_fn)(int, pid_t, void *, void *);

static ptrace_fn real_ptrace;
static size_t host_xstate_size;   /* 0 = not known yet */
static unsigned char *pad_buf;    /* host_xstate_size bytes; UML traces from one thread */

static ptrace_fn get_real(void)
{
    if (!real_ptrace)
        real_ptrace = (ptrace_fn)dlsym(RTLD_NEXT, "ptrace");
    return real_ptrace;
}

/* Ask the kernel how big its XSAVE regset is, using the tracee at hand. */
static size_t probe_size(pid_t pid)
{
    unsigned char *probe = calloc(1, PROBE_SIZE);
    struct iovec iov = { probe, PROBE_SIZE };
    size_t n = 0;

    if (probe && get_real()(PTRACE_GETREGSET, pid, (void *)(long)NT_X86_XSTATE, &iov) == 0)
        n = iov.iov_len;
    free(probe);
    return n;
}

long ptrace(enum __ptrace_request request, ...)
{
    va_list ap;
    pid_t pid;
    void *addr, *data;

    va_start(ap, request);
    pid = va_arg(ap, pid_t);
    addr = va_arg(ap, void *);
    data = va_arg(ap, void *);
    va_end(ap);

    if (request == PTRACE_SETREGSET && (long)addr == NT_X86_XSTATE && data) {
        struct iovec *uiov = data;

        if (!host_xstate_size) {
            int saved = errno;
            host_xstate_size = probe_size(pid);
            if (host_xstate_size)
                pad_buf = malloc(host_xstate_size);
            if (!pad_buf)
                host_xstate_size = (size_t)-1;   /* give up: pass calls through */
            errno = saved;
        }
        if (host_xstate_size != (size_t)-1 && uiov->iov_len < host_xstate_size) {
            struct iovec iov = { pad_buf, host_xstate_size };

            memcpy(pad_buf, uiov->iov_base, uiov->iov_len);
            memset(pad_buf + uiov->iov_len, 0, host_xstate_size - uiov->iov_len);
            return get_real()(request, pid, addr, &iov);
        }
    }
    return get_real()(request, pid, addr, data);
}
