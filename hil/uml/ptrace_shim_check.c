/*
 * Check for ptrace_shim.c (built and run by tests/test_vcan.py): a traced child's XSAVE
 * state is written back with a buffer shorter than the host's full size, as the stock
 * linux.uml does. Without the shim the host kernel answers EFAULT (exit 1); with the
 * shim preloaded the write succeeds (exit 0). Exit 2: the check cannot run here.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <signal.h>
#include <stdio.h>
#include <sys/ptrace.h>
#include <sys/uio.h>
#include <sys/wait.h>
#include <unistd.h>

#define NT_X86_XSTATE_ 0x202
#define SHORT_SIZE (512 + 64 + 256)   /* legacy area + XSAVE header + AVX upper halves */

int main(void)
{
    static unsigned char buf[1 << 16];
    struct iovec iov = { buf, sizeof buf };
    int status;
    long r;
    pid_t pid = fork();

    if (pid < 0)
        return 2;
    if (pid == 0) {
        ptrace(PTRACE_TRACEME, 0, 0, 0);
        raise(SIGSTOP);
        _exit(0);
    }
    waitpid(pid, &status, 0);
    if (ptrace(PTRACE_GETREGSET, pid, (void *)NT_X86_XSTATE_, &iov) != 0 || iov.iov_len <= SHORT_SIZE) {
        printf("cannot run: xstate regset unavailable or small (%zu bytes)\n", iov.iov_len);
        kill(pid, SIGKILL);
        return 2;
    }
    printf("host xstate size %zu\n", iov.iov_len);
    iov.iov_len = SHORT_SIZE;
    r = ptrace(PTRACE_SETREGSET, pid, (void *)NT_X86_XSTATE_, &iov);
    printf("short SETREGSET: %s\n", r == 0 ? "ok" : "failed");
    if (r != 0)
        perror("ptrace");
    kill(pid, SIGKILL);
    waitpid(pid, &status, 0);
    return r == 0 ? 0 : 1;
}
